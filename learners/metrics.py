"""Evaluation metrics of the paper, per seed, and their mean +- std over seeds.

All functions take a :class:`learners.models.base.StackedModel` (S seeds evaluated at once) and
numpy arrays ``[B, n]`` (or trajectories ``[B, T, n]``); per-seed results are ``[S]`` arrays.

- nMSE: ``mean_{b, j} (x_hat - x)^2 / var_j(x)`` (per-joint variance of the target over the test set,
  floored: :func:`floored_variance`) of the torque and of its components: inertial ``H qdd``,
  Coriolis/centrifugal ``c``, gravity ``g``; components of black-box models come from f^-1 at
  structured points (see ``models.base``). :func:`tau_nmse` is the torque nMSE of any numpy
  ``DynamicsModel``.
- samples where a model's inverse is undefined (black-box Hamiltonian whose p(q, qd) did not converge)
  are excluded from the nMSEs and counted in ``inverse_invalid_frac``.
- ``state_error``: nMSE of the forward model's acceleration qdd (the state derivative); samples where
  the forward map is undefined (singular black-box Hessian) are counted in ``forward_invalid_frac``
  and excluded.
- valid prediction time (:func:`valid_prediction_time`): ``"paper"`` preset - first time the squared
  joint-angle error ``||q_hat - q||^2`` exceeds 1e-2 rad^2; ``"botev"`` - first time
  ``||x_hat - x|| / (||x_hat|| + ||x||)`` exceeds 0.025 with ``x = (q, qd)``. A diverged
  (undefined) step ends the valid time.
- energy drift: ``max_t |E_t - E_0|`` (J) of the model's own energy along its rollout.
- calibration of an ensemble's spread against its error (:func:`calibration`): Spearman rank
  correlation, AUROC of the spread for the top-10 % errors, a binned reliability table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from learners.errors import EnergyNotAvailableError
from learners.losses import rk4_rollout
from learners.models.base import StackedModel
from sim.errors import DatasetError

VPT_PRESETS = {"paper": 1e-2, "botev": 0.025}
VAR_FLOOR = 1e-12  # absolute floor of a joint's target variance in the nMSE (SI units squared)
PASSIVE_VAR_FLOOR = 1e-2  # relative variance floor for systems with a passive joint (floored_variance)


def summarize(per_seed) -> dict:
    """``{"mean", "std", "per_seed"}`` of a per-seed metric (NaN seeds ignored in mean/std)."""
    a = np.asarray(per_seed, dtype=np.float64)
    finite = a[np.isfinite(a)]
    mean = float(finite.mean()) if finite.size else float("nan")
    std = float(finite.std()) if finite.size else float("nan")
    return {"mean": mean, "std": std, "per_seed": [float(x) if np.isfinite(x) else None for x in a]}


def floored_variance(x: np.ndarray, rel_floor: float = 0.0) -> np.ndarray:
    """Per-joint variance ``[n]`` of ``x [B, n]``, floored at ``max(VAR_FLOOR, rel_floor * max_j var_j)``.

    ``rel_floor`` > 0 for a system with a passive joint, whose recorded torque is exactly zero
    (``PASSIVE_VAR_FLOOR``): its error is then measured against the other joints' scale."""
    var = np.var(np.asarray(x, dtype=np.float64), axis=0)
    return np.maximum(var, max(VAR_FLOOR, rel_floor * float(var.max(initial=0.0))))


def nmse(
    pred: np.ndarray, target: np.ndarray, valid: np.ndarray | None = None, rel_floor: float = 0.0
) -> np.ndarray:
    """Per-seed nMSE: pred ``[S, B, n]``, target ``[B, n]`` -> ``[S]`` (variance floor:
    :func:`floored_variance`); with ``valid [S, B]`` over the valid samples only, NaN for a seed
    without one (never a perfect score for a model that predicted nothing)."""
    var = floored_variance(target, rel_floor)
    err = (pred - target[None]) ** 2 / var
    if valid is None:
        return err.mean(axis=(1, 2))
    err = np.where(valid[..., None], err, 0.0)
    count = valid.sum(axis=1)
    return np.where(count > 0, err.sum(axis=(1, 2)) / np.maximum(count * target.shape[1], 1), np.nan)


def tau_nmse(model, arrays: dict[str, np.ndarray], rel_floor: float = 0.0) -> float:
    """The torque nMSE (:func:`nmse`) of any numpy ``DynamicsModel`` (one seed, e.g. ``dynamics(k)``
    of a learned model, an analytic model) on ``arrays`` ``{q, qd, qdd, tau}`` ``[B, n]``."""
    q, qd, qdd, tau = (np.asarray(arrays[k], dtype=np.float64) for k in ("q", "qd", "qdd", "tau"))
    pred = np.asarray(model.inverse(q, qd, qdd), dtype=np.float64)
    return float(nmse(pred[None], tau, rel_floor=rel_floor)[0])


NATIVE_INVERSE_KEYS = ("q", "p", "pdot")  # a Hamiltonian model's inverse inputs (observed momentum)


def native_inverse_keys(model: StackedModel) -> tuple[str, str, str]:
    """The inputs of ``model``'s inverse in its own phase-space coordinates: ``(q, p, pdot)`` for a
    Hamiltonian model (``tau = pdot + dH/dq``, the paper's protocol "when the corresponding phase
    space coordinates are observed"), ``(q, qd, qdd)`` otherwise."""
    return NATIVE_INVERSE_KEYS if model.coords == "p" else ("q", "qd", "qdd")


def stacked_inverse(
    model: StackedModel, arrays: dict[str, np.ndarray], native: bool = False, chunk: int = 4096
) -> np.ndarray:
    """Every seed's torque ``[S, B, n]`` at the states of ``arrays`` (``[B, n]`` each): the inverse
    model at ``(q, qd, qdd)``, or with ``native`` at :func:`native_inverse_keys` (a Hamiltonian
    model then needs the observed ``p`` and ``pdot``: :class:`sim.errors.DatasetError` naming them if
    absent). Non-finite predictions stay NaN.
    """
    keys = native_inverse_keys(model) if native else ("q", "qd", "qdd")
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise DatasetError(f"{model.name}: its {'native ' if native else ''}inverse needs arrays {missing}")
    fn = model.inverse_native_t if keys == NATIVE_INVERSE_KEYS else model.inverse_t
    x = [np.asarray(arrays[k], dtype=np.float64) for k in keys]
    preds = []
    for s in range(0, len(x[0]), chunk):
        with torch.no_grad():
            preds.append(_np(fn(*(_t(model, v[s : s + chunk]) for v in x))))
    return np.concatenate(preds, axis=1)


def stacked_tau_nmse(
    model: StackedModel, arrays: dict[str, np.ndarray], native: bool = False, chunk: int = 4096
) -> np.ndarray:
    """Per-seed torque nMSE ``[S]`` of a stacked model's inverse model (:func:`stacked_inverse`, at
    ``(q, qd, qdd)`` or ``native``) against ``arrays["tau"]`` (samples with a non-finite prediction left
    out, as in :func:`inverse_metrics`; NaN for a seed without one finite prediction)."""
    pred = stacked_inverse(model, arrays, native, chunk)
    ok = np.isfinite(pred).all(-1)
    return nmse(np.nan_to_num(pred), np.asarray(arrays["tau"], dtype=np.float64), ok)


def budget_points(budget: int, points: int) -> list[int]:
    """``points`` steps in 1 .. budget, spaced geometrically (learning curves flatten in log time),
    always ending at ``budget``; [] for no budget or no points."""
    if budget < 1 or points < 1:
        return []
    return sorted({int(round(x)) for x in np.geomspace(1, budget, points)} | {budget})


def plateau(steps: Sequence[float], values: Sequence[float], tail: float = 0.5) -> dict:
    """How much a learning curve still falls over the last ``tail`` of its (log) budget.

    steps, values: a curve's budget points and its metric (e.g. held-out nMSE, > 0). Returns
    ``{"ratio": value at the end / value at the start of the tail, "flat": ratio > 0.5}``: a curve
    that lost less than half its value over the last half of a log-spaced budget (its last doubling or
    more) has flattened; one still falling faster wants a larger budget. Non-finite or too few points:
    ratio NaN, flat False."""
    st, va = np.asarray(steps, dtype=np.float64), np.asarray(values, dtype=np.float64)
    if len(st) < 2 or not np.isfinite(va).all() or (va <= 0).any() or st[-1] <= 0:
        return {"ratio": float("nan"), "flat": False}
    start = st[-1] ** (1.0 - tail) * max(st[0], 1.0) ** tail  # the tail's start in log budget
    ratio = float(va[-1] / np.interp(np.log(start), np.log(np.maximum(st, 1.0)), va))
    return {"ratio": ratio, "flat": bool(ratio > 0.5)}


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to(torch.float64).numpy()


def _t(model: StackedModel, x: np.ndarray) -> torch.Tensor:
    return model._t(np.asarray(x, dtype=np.float64))


VECTOR_QUANTITIES = ("tau", "m", "c", "g", "qdd")  # [S, B, n] predictions; a data set's target keys


def seed_predictions(
    model: StackedModel, arrays: dict[str, np.ndarray], chunk: int = 4096, structure: bool = True
) -> dict[str, np.ndarray]:
    """Every seed's predictions at the states of ``arrays`` (``q, qd, qdd, tau`` ``[B, n]``):
    ``tau`` (inverse at qdd), ``m = H qdd``, ``c``, ``g``, ``qdd`` (forward at tau) ``[S, B, n]`` and
    ``valid [S, B]`` (the forward map is defined); with ``structure`` also ``H [S, B, n, n]`` and the
    energy ``T, V [S, B]`` (absent for a model without energy). Non-finite predictions stay NaN."""
    q, qd, qdd, tau = (np.asarray(arrays[k], dtype=np.float64) for k in ("q", "qd", "qdd", "tau"))
    outs: dict[str, list] = {k: [] for k in (*VECTOR_QUANTITIES, "valid", "H", "T", "V")}
    energy = structure
    for s in range(0, len(q), chunk):
        sl = slice(s, s + chunk)
        qt, qdt, qddt, taut = (_t(model, x[sl]) for x in (q, qd, qdd, tau))
        with torch.no_grad():
            outs["tau"].append(_np(model.inverse_t(qt, qdt, qddt)))
            outs["m"].append(_np(model.inertial_t(qt, qddt)))
            outs["c"].append(_np(model.coriolis_t(qt, qdt)))
            outs["g"].append(_np(model.gravity_t(qt)))
            f, v = model.forward_t(qt, qdt, taut)
            outs["qdd"].append(_np(f))
            outs["valid"].append(_np(v).astype(bool))
            if structure:
                outs["H"].append(_np(model.mass_matrix_t(qt)))
            if energy:
                try:
                    kin, pot = model.energy_t(qt, qdt)
                except (EnergyNotAvailableError, NotImplementedError):
                    energy = False  # the FF-NN: no energy
                else:
                    outs["T"].append(_np(kin))
                    outs["V"].append(_np(pot))
    return {k: np.concatenate(v, axis=1) for k, v in outs.items() if v}


def inverse_metrics(
    model: StackedModel, test: dict[str, np.ndarray], chunk: int = 4096
) -> dict[str, np.ndarray]:
    """tau / inertial / coriolis / gravity nMSE and forward-model state error, per seed.

    ``test`` needs ``q, qd, qdd, tau`` and, for the components, ``m`` (= H qdd), ``c``, ``g``.
    ``tau_native_nmse``: the torque nMSE in the model's own coordinates (:func:`native_inverse_keys`;
    for a Hamiltonian model only where ``test`` has ``p`` and ``pdot``), the paper's protocol.
    """
    qdd, tau = (np.asarray(test[k], dtype=np.float64) for k in ("qdd", "tau"))
    cat = seed_predictions(model, test, chunk, structure=False)
    valid = cat["valid"] & np.isfinite(cat["qdd"]).all(-1)
    inv_ok = np.isfinite(cat["tau"]).all(-1)
    res = {"tau_nmse": nmse(np.nan_to_num(cat["tau"]), tau, inv_ok)}
    if model.coords != "p":
        res["tau_native_nmse"] = res["tau_nmse"]  # the same inputs (q, qd, qdd)
    elif all(k in test for k in NATIVE_INVERSE_KEYS):
        res["tau_native_nmse"] = stacked_tau_nmse(model, test, native=True, chunk=chunk)
    for key, name in (("m", "inertial_nmse"), ("c", "coriolis_nmse"), ("g", "gravity_nmse")):
        if key in test:
            ok = np.isfinite(cat[key]).all(-1)
            res[name] = nmse(np.nan_to_num(cat[key]), np.asarray(test[key], dtype=np.float64), ok)
    res["inverse_invalid_frac"] = 1.0 - inv_ok.mean(axis=1)
    res["state_error"] = nmse(np.where(valid[..., None], cat["qdd"], 0.0), qdd, valid)
    res["forward_invalid_frac"] = 1.0 - valid.mean(axis=1)
    res["_pred"] = cat  # raw predictions for figures
    return res


def rollout(
    model: StackedModel, q0, qd0, tau, dt: float, substeps: int = 1, p0=None, backend: str = "auto"
) -> dict[str, np.ndarray]:
    """Roll the model out from ``q0, qd0 [B, n]`` under ``tau [B, T, n]`` (ZOH, RK4 substeps).

    Hamiltonian models integrate (q, p) from ``p0`` (default: the model's own p(q0, qd0)).
    ``backend``: ``"auto"`` uses the model's ``fast_rollout`` (Warp, structured models) when it has one,
    ``"torch"`` always the torch RK4 of :func:`learners.losses.rk4_rollout`.
    Returns ``q, qd [S,B,T+1,n]``, ``p`` (Hamiltonian models), ``valid [S,B,T+1]``, ``energy [S,B,T+1]``
    (NaN for models without energy).
    """
    S = model.S
    q0t, qd0t = _t(model, q0), _t(model, qd0)
    taut = (
        torch.as_tensor(np.asarray(tau, dtype=np.float64), dtype=model.dtype)
        .unsqueeze(0)
        .expand(S, -1, -1, -1)
    )
    with torch.no_grad():
        if model.coords == "p":
            v0 = model.to_native(q0t, qd0t) if p0 is None else _t(model, p0)
        else:
            v0 = qd0t
        fast = getattr(model, "fast_rollout", None) if backend == "auto" else None
        if fast is not None:
            q, v, ok = fast(q0t, v0, taut, dt, substeps)
        else:
            q, v, ok = rk4_rollout(model, q0t, v0, taut, dt, substeps)
        B, T1 = q.shape[1], q.shape[2]
        flat = lambda x: x.reshape(S, B * T1, -1)  # noqa: E731
        out = {"q": _np(q), "valid": _np(ok).astype(bool)}
        if model.coords == "p":
            out["p"] = _np(v)
            qd = model.velocity(flat(q), flat(v)).reshape(q.shape)
        else:
            qd = v
        out["qd"] = _np(qd)
        if model.has_energy:
            if model.coords == "p":
                T, V = (
                    model.ref.energy(flat(q), flat(v))
                    if hasattr(model, "ref")
                    else _ham_energy(model, flat(q), flat(v))
                )
            else:
                T, V = model.energy_t(flat(q), flat(qd))
            out["energy"] = _np(T + V).reshape(S, B, T1)
        else:
            out["energy"] = np.full((S, B, T1), np.nan)
    return out


def _ham_energy(model, q, p):
    H = model.hamiltonian_t(q, p)
    V = model.hamiltonian_t(q, torch.zeros_like(p))
    return H - V, V


def valid_prediction_time(
    q_pred, q_true, dt: float, preset: str = "paper", qd_pred=None, qd_true=None, valid=None
) -> np.ndarray:
    """First time (s) the error exceeds the preset threshold; ``[S, B]``. Full horizon if never.

    q_pred ``[S,B,T+1,n]``, q_true ``[B,T+1,n]``; ``botev`` also needs the velocities.
    """
    thr = VPT_PRESETS[preset]
    if preset == "paper":
        err = ((q_pred - q_true[None]) ** 2).sum(-1)
    else:
        x_hat = np.concatenate([q_pred, qd_pred], -1)
        x = np.concatenate([q_true, qd_true], -1)[None]
        err = np.linalg.norm(x_hat - x, axis=-1) / (
            np.linalg.norm(x_hat, axis=-1) + np.linalg.norm(x, axis=-1) + 1e-12
        )
    bad = ~(err <= thr)  # NaN counts as exceeded
    if valid is not None:
        bad |= ~valid
    T1 = q_pred.shape[2]
    first = np.where(bad.any(-1), bad.argmax(-1), T1)
    return first * dt


def energy_drift(energy: np.ndarray) -> np.ndarray:
    """``max_t |E_t - E_0|`` per seed and trajectory ``[S, B]`` (NaN if the rollout diverged)."""
    return (
        np.nanmax(np.abs(energy - energy[..., :1]), axis=-1)
        if np.isfinite(energy).any()
        else np.full(energy.shape[:2], np.nan)
    )


def energy_tracking_error(
    model: StackedModel, q: np.ndarray, qd: np.ndarray, energy: np.ndarray
) -> np.ndarray:
    """RMS over time of the learned energy along true trajectories minus the true energy, each
    trajectory's mean offset removed (V is defined up to a constant): ``[S, B]`` in J.

    q, qd ``[B, T, n]`` and energy ``[B, T]`` are the true states and energy."""
    B, T, n = q.shape
    with torch.no_grad():
        kin, pot = model.energy_t(_t(model, q.reshape(B * T, n)), _t(model, qd.reshape(B * T, n)))
    err = (_np(kin) + _np(pot)).reshape(-1, B, T) - energy[None]
    err = err - err.mean(-1, keepdims=True)
    return np.sqrt((err**2).mean(-1))


# ---------------------------------------------------------------------------------------------- calibration
# How well an ensemble's spread (the S stacked seeds' disagreement) predicts its error, per sample:
# rank correlation, the AUROC of the spread as a detector of the largest errors, and a reliability
# table (error against spread, binned by spread).


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..B of ``x [B]``, ties given their average rank (scipy.stats.rankdata)."""
    from scipy.stats import rankdata

    return rankdata(np.asarray(x, dtype=np.float64))


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation of ``x, y [B]`` (Pearson correlation of their average ranks); NaN
    when either is constant."""
    rx, ry = _ranks(x), _ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float((rx * rx).sum() * (ry * ry).sum()))
    return float((rx * ry).sum() / den) if den > 0 else float("nan")


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score [B]`` for detecting ``positive [B]`` (bool): the probability
    that a random positive scores above a random negative, ties counting one half (Mann-Whitney U);
    NaN without both classes."""
    pos = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = _ranks(score)
    return float((r[pos].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def top_fraction(error: np.ndarray, fraction: float = 0.1) -> np.ndarray:
    """``[B]`` bool: the ``ceil(fraction B)`` samples of largest ``error`` (ties broken by position)."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    e = np.asarray(error, dtype=np.float64)
    k = math.ceil(fraction * e.size)
    out = np.zeros(e.size, dtype=bool)
    out[np.argsort(-e, kind="stable")[:k]] = True
    return out


def reliability(spread: np.ndarray, error: np.ndarray, bins: int = 10) -> dict[str, list]:
    """Error against predicted spread in ``bins`` equal-count bins of the spread: per bin the mean
    spread, the mean error and the sample count (a calibrated spread has mean error ~ mean spread
    when both are the same kind of quantity, e.g. variances)."""
    s, e = np.asarray(spread, dtype=np.float64), np.asarray(error, dtype=np.float64)
    order = np.argsort(s, kind="stable")
    parts = [p for p in np.array_split(order, min(bins, s.size)) if p.size] if s.size else []
    return {
        "spread_mean": [float(s[p].mean()) for p in parts],
        "error_mean": [float(e[p].mean()) for p in parts],
        "count": [int(p.size) for p in parts],
    }


def calibration(spread: np.ndarray, error: np.ndarray, fraction: float = 0.1, bins: int = 10) -> dict:
    """Spread-error calibration of an ensemble over B samples: ``spearman``, ``auroc`` (of the spread
    for the top ``fraction`` errors), ``reliability`` (:func:`reliability`), and the mean spread and
    error; samples with a non-finite spread or error are left out and counted (``invalid``); with
    fewer than 2 finite samples every statistic is NaN."""
    s, e = np.asarray(spread, dtype=np.float64), np.asarray(error, dtype=np.float64)
    if s.shape != e.shape or s.ndim != 1:
        raise ValueError(f"spread and error must be [B] arrays of one shape, got {s.shape} and {e.shape}")
    ok = np.isfinite(s) & np.isfinite(e)
    s, e = s[ok], e[ok]
    ok_n = s.size >= 2  # fewer: e.g. a black-box forward map undefined everywhere (a result)
    nan = float("nan")
    return {
        "samples": int(s.size),
        "invalid": int((~ok).sum()),
        "spearman": spearman(s, e) if ok_n else nan,
        "auroc": auroc(s, top_fraction(e, fraction)) if ok_n else nan,
        "top_fraction": fraction,
        "mean_spread": float(s.mean()) if ok_n else nan,
        "mean_error": float(e.mean()) if ok_n else nan,
        "reliability": reliability(s, e, bins),
    }
