"""Ensembles for free: the S seeds a :class:`~learners.models.base.StackedModel` trains at once, read
as an ensemble whose spread estimates the model's uncertainty.

- :func:`learners.metrics.seed_predictions`: every seed's ``tau`` (inverse at qdd), its parts
  ``m = H qdd``, ``c``, ``g``, ``qdd`` (forward at tau), ``H`` and the energy ``T``, ``V`` at B states
  (``[S, B, ...]``; no energy for the FF-NN), one batched torch evaluation per chunk.
- :func:`ensemble_stats`: their mean and standard deviation over the seeds, per state.
- :func:`sample_spread` / :func:`sample_error`: per state, the ensemble variance and the squared error
  of the ensemble mean, each normalised per joint by the target's variance (the nMSE's scale), so
  ``mean(sample_error)`` is the ensemble mean's nMSE and the two are the same kind of quantity.
- :func:`evaluate_ensemble`: both and their calibration (:func:`learners.metrics.calibration`) on a
  labelled set.
- :func:`ensemble_rollout`: the seeds' rollouts (:func:`learners.metrics.rollout`) and their mean,
  spread over time and the spread's growth.

Units: SI (N m, rad/s², J); spreads and errors of normalised quantities are dimensionless.
"""

from __future__ import annotations

import numpy as np

from learners.metrics import (
    VECTOR_QUANTITIES,
    calibration,
    floored_variance,
    nmse,
    rollout,
    seed_predictions,
    summarize,
)
from learners.models.base import StackedModel


def ensemble_stats(pred: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """``{quantity: {"mean", "std"}}`` over the seed axis (axis 0) of each prediction but ``valid``;
    NaN seeds of a state are left out of its statistics (NaN where no seed is finite)."""
    out = {}
    for k, v in pred.items():
        if k == "valid":
            continue
        finite = np.isfinite(v)
        count = finite.sum(axis=0)
        x = np.where(finite, v, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(count > 0, x.sum(axis=0) / count, np.nan)
            var = np.where(finite, (v - mean[None]) ** 2, 0.0).sum(axis=0) / count
        out[k] = {"mean": mean, "std": np.sqrt(np.where(count > 0, var, np.nan))}
    return out


def sample_spread(pred: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``[B]``: the ensemble variance of ``pred [S, B, n]`` over seeds, per joint divided by
    ``scale [n]`` (the target's variance), averaged over joints (NaN if a seed is not finite)."""
    return (np.var(pred, axis=0) / scale).mean(-1)


def sample_error(pred: np.ndarray, target: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``[B]``: the squared error of the ensemble mean of ``pred [S, B, n]`` against ``target [B, n]``,
    per joint divided by ``scale [n]``, averaged over joints (its mean is the ensemble mean's nMSE)."""
    return ((pred.mean(axis=0) - target) ** 2 / scale).mean(-1)


def evaluate_ensemble(
    model: StackedModel,
    arrays: dict[str, np.ndarray],
    quantity: str = "tau",
    rel_floor: float = 0.0,
    fraction: float = 0.1,
    bins: int = 10,
    pred: dict | None = None,
    scale: np.ndarray | None = None,
) -> dict:
    """The ensemble of ``model``'s seeds on ``arrays``: per-state spread and error of ``quantity``
    (one of VECTOR_QUANTITIES, the data set's key of its target; normalised by the target's floored
    variance, as the nMSE is), their calibration, the ensemble mean's nMSE and the seeds' own nMSEs.
    ``pred``: the :func:`seed_predictions` at these states when the caller has them; ``scale [n]``:
    the per-joint normalisation (default: this set's floored target variance; pass the training
    domain's to compare sets in one unit). The seeds' nMSEs use this set's own variance."""
    if quantity not in VECTOR_QUANTITIES:
        raise ValueError(f"unknown quantity {quantity!r}; known: {', '.join(VECTOR_QUANTITIES)}")
    if model.S < 2:
        raise ValueError(f"an ensemble needs at least 2 seeds, the model has {model.S}")
    pred = seed_predictions(model, arrays) if pred is None else pred
    target = np.asarray(arrays[quantity], dtype=np.float64)
    scale = floored_variance(target, rel_floor) if scale is None else np.asarray(scale, dtype=np.float64)
    p = pred[quantity]
    spread, error = sample_spread(p, scale), sample_error(p, target, scale)
    finite = np.isfinite(p).all(-1)
    return {
        "quantity": quantity,
        "seeds": int(model.S),
        "scale": scale.tolist(),
        **calibration(spread, error, fraction, bins),
        "ensemble_error": float(np.nanmean(np.where(np.isfinite(spread), error, np.nan))),
        "seed_nmse": summarize(nmse(np.nan_to_num(p), target, finite, rel_floor)),
    }


def ensemble_rollout(
    model: StackedModel, q0, qd0, tau, dt: float, substeps: int = 1, p0=None
) -> dict[str, np.ndarray]:
    """Every seed's rollout from ``q0, qd0 [B, n]`` under ``tau [B, T, n]``
    (:func:`learners.metrics.rollout`) and, over the seeds, the mean and std of ``q`` and ``qd``
    ``[B, T+1, n]`` and the position spread ``q_spread [B, T+1]`` (rad: the root of the summed
    per-joint ensemble variance); a diverged seed's steps count as NaN."""
    ro = rollout(model, q0, qd0, tau, dt, substeps, p0=p0)
    keep = ro["valid"][..., None]
    out = {"seeds_q": ro["q"], "seeds_qd": ro["qd"], "valid": ro["valid"]}
    for k in ("q", "qd"):
        x = np.where(keep, ro[k], np.nan)
        out[f"{k}_mean"] = np.nanmean(x, axis=0) if np.isfinite(x).any() else np.full(x.shape[1:], np.nan)
        out[f"{k}_std"] = np.nanstd(x, axis=0) if np.isfinite(x).any() else np.full(x.shape[1:], np.nan)
    out["q_spread"] = np.sqrt((out["q_std"] ** 2).sum(-1))
    return out
