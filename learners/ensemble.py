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

import warnings
from collections.abc import Sequence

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
from sim.protocol import batched_terms_at, kinetic_energy_at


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


def _finite_seeds(pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``pred [S, B, n]`` with the seeds whose prediction of a state is not finite masked (NaN), and
    ``[B]``: whether at least two seeds predict the state (a spread is defined)."""
    finite = np.isfinite(pred).all(-1)
    return np.where(finite[..., None], pred, np.nan), finite.sum(axis=0) >= 2


def sample_spread(pred: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``[B]``: the ensemble variance of ``pred [S, B, n]`` over the seeds that predict the state (a
    black-box forward map may be undefined for some), per joint divided by ``scale [n]`` (the target's
    variance), averaged over joints; NaN where fewer than two seeds predict it."""
    x, ok = _finite_seeds(pred)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN states: NaN, masked below
        var = (np.nanvar(x, axis=0) / scale).mean(-1)
    return np.where(ok, var, np.nan)


def sample_error(pred: np.ndarray, target: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``[B]``: the squared error of the ensemble mean (over the seeds that predict the state) of
    ``pred [S, B, n]`` against ``target [B, n]``, per joint divided by ``scale [n]``, averaged over
    joints (its mean is the ensemble mean's nMSE); NaN where fewer than two seeds predict it."""
    x, ok = _finite_seeds(pred)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        err = ((np.nanmean(x, axis=0) - target) ** 2 / scale).mean(-1)
    return np.where(ok, err, np.nan)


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
    defined = np.isfinite(spread) & np.isfinite(error)
    return {
        "quantity": quantity,
        "seeds": int(model.S),
        "scale": scale.tolist(),
        **calibration(spread, error, fraction, bins),
        "ensemble_error": float(error[defined].mean()) if defined.any() else float("nan"),
        "seed_nmse": summarize(nmse(np.nan_to_num(p), target, finite, rel_floor)),
    }


def calibrate_sets(
    model: StackedModel,
    sets: dict[str, dict[str, np.ndarray]],
    mixed: dict[str, tuple[str, str]],
    quantities: tuple[str, ...] = ("tau",),
    rel_floor: float = 0.0,
    pred: dict[str, dict] | None = None,
) -> dict[str, dict[str, dict]]:
    """``{quantity: {set: evaluate_ensemble(...)}}`` on each named set (the first is the domain:
    every set is normalised by its floored target variance, so all are in one unit) and on each
    ``mixed[name] = (a, b)``, sets a and b together; the seeds' predictions once per set (``pred``:
    those the caller has already, by set name)."""
    pred = dict(pred or {})
    pred |= {k: seed_predictions(model, d) for k, d in sets.items() if k not in pred}
    data = dict(sets)
    for name, (a, b) in mixed.items():
        data[name] = {k: np.concatenate([sets[a][k], sets[b][k]]) for k in sets[a] if k in sets[b]}
        pred[name] = {k: np.concatenate([pred[a][k], pred[b][k]], axis=1) for k in pred[a]}
    domain = next(iter(sets.values()))
    out = {}
    for q in quantities:
        unit = floored_variance(np.asarray(domain[q], dtype=np.float64), rel_floor)
        out[q] = {k: evaluate_ensemble(model, data[k], q, rel_floor, pred=pred[k], scale=unit) for k in data}
    return out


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


# ---------------------------------------------------------------------------------------------- in the loop
class EnsembleDynamics:
    """The mean over the seeds of a stacked model as a float64 numpy DynamicsModel, remembering the
    seeds' spread of its last call: for controllers that act on the ensemble mean and a supervisor
    that watches the spread (:class:`hil_emulator.supervisor.UncertaintySupervisor`).

    Every protocol method returns the mean over seeds ``[B, ...]`` of the all-seeds view
    (``model.dynamics()``: one Warp launch for all S seeds of a structured model) and sets
    ``last_std`` (the std over seeds of the same result, ``[B, ...]``). The single-state methods
    (:func:`sim.protocol.inverse_at`, ``terms_at``) set ``uncertainty``: the largest per-joint std of
    tau over the seeds divided by ``tau_scale [n]`` (N m; default 1: unnormalised)."""

    def __init__(self, model: StackedModel, tau_scale=None):
        if model.S < 2:
            raise ValueError(f"an ensemble needs at least 2 seeds, the model has {model.S}")
        self.all = model.dynamics()
        self.n_dof = model.n_dof
        self.n_seeds = model.S
        self.name = f"{model.name}-ensemble"
        scale = np.ones(self.n_dof) if tau_scale is None else np.asarray(tau_scale, dtype=np.float64)
        if scale.shape != (self.n_dof,) or not np.all(np.isfinite(scale) & (scale > 0)):
            raise ValueError(f"tau_scale must be {self.n_dof} positive numbers, got {tau_scale!r}")
        self.tau_scale = scale
        self._scale = scale.tolist()
        self.last_std: np.ndarray | None = None
        self.last_tau_std: np.ndarray | None = None
        self.uncertainty = 0.0

    def _mean(self, x) -> np.ndarray:
        """Mean over the seed axis of ``x [S, ...]``; ``last_std`` its std."""
        x = np.asarray(x, dtype=np.float64)
        self.last_std = x.std(axis=0)
        return x.mean(axis=0)

    def uncertainties(self, tau_std: np.ndarray) -> np.ndarray:
        """The uncertainty of states ``[...]`` from their per-joint tau std over seeds ``[..., n]``:
        ``max_j std_j / tau_scale_j``."""
        return (np.asarray(tau_std) / self.tau_scale).max(axis=-1)

    def _tau_uncertainty(self, stats: Sequence[float]) -> list[float]:
        """Sets ``uncertainty`` from a ``seed_stats_at`` read; returns the seeds' mean tau [n]."""
        n = self.n_dof
        m = 5 * n + n * n + 2  # one seed's outputs
        std = stats[m + 4 * n : m + 5 * n]
        self.uncertainty = max(x / scale for x, scale in zip(std, self._scale, strict=True))
        return list(stats[4 * n : 5 * n])

    def inverse(self, q, qd, qdd) -> np.ndarray:
        out = self._mean(self.all.inverse(q, qd, qdd))
        self.last_tau_std = self.last_std  # kept past the calls of other quantities (terms_at)
        return out

    def forward(self, q, qd, tau) -> np.ndarray:
        return self._mean(self.all.forward(q, qd, tau))

    def mass_matrix(self, q) -> np.ndarray:
        return self._mean(self.all.mass_matrix(q))

    def coriolis(self, q, qd) -> np.ndarray:
        return self._mean(self.all.coriolis(q, qd))

    def gravity(self, q) -> np.ndarray:
        return self._mean(self.all.gravity(q))

    def energy(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        t, v = self.all.energy(q, qd)
        return self._mean(t), self._mean(v)

    def _stats_at(self, q, qd, qdd) -> Sequence[float] | None:
        """The seeds' mean and std of every output at one state from the view's captured all-seeds
        call, which reduces over the seeds in the same replay (the Warp view's ``seed_stats_at``), or
        None for a view without one."""
        fast = getattr(self.all, "seed_stats_at", None)
        return None if fast is None else fast(list(q), list(qd), None if qdd is None else list(qdd))

    def inverse_at(self, q: list[float], qd: list[float], qdd: list[float]) -> list[float]:
        """The seeds' mean ``tau`` at one state (one all-seeds evaluation); sets ``uncertainty``."""
        stats = self._stats_at(q, qd, qdd)
        if stats is not None:
            return self._tau_uncertainty(stats)
        tau = np.asarray(self.all.inverse(np.array([q]), np.array([qd]), np.array([qdd])), dtype=np.float64)
        self.uncertainty = float(self.uncertainties(tau[:, 0].std(axis=0)))
        return tau[:, 0].mean(axis=0).tolist()

    def terms_at(self, q, qd, qd_energy) -> tuple[list[Sequence[float]], list[float], float, float]:
        """The seeds' mean ``(A, b, T, V)`` at one state; ``uncertainty`` from the spread of ``b`` (the
        torque at zero acceleration). One captured all-seeds evaluation where the view has
        ``seed_stats_at`` (the Warp view: A = H, T = 1/2 qd_e^T H qd_e is linear in H), else
        :func:`sim.protocol.batched_terms_at` on the mean."""
        stats = self._stats_at(q, qd, None)
        if stats is None:
            out = batched_terms_at(self, q, qd, qd_energy)
            self.uncertainty = float(self.uncertainties(self.last_tau_std[0]))  # b's row
            return out
        n = self.n_dof
        b = self._tau_uncertainty(stats)
        k = 5 * n
        h = [stats[k + i * n : k + i * n + n] for i in range(n)]
        return h, b, kinetic_energy_at(h, qd_energy), stats[k + n * n + 1]


def _seed_torques(ensemble: EnsembleDynamics, arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Every seed's tau ``[S, B, n]`` at the states of ``arrays`` (``q, qd, qdd [B, n]``; one batched
    all-seeds evaluation) and the states' uncertainty ``[B]`` (``EnsembleDynamics.uncertainty``)."""
    states = [np.asarray(arrays[k], dtype=np.float64) for k in ("q", "qd", "qdd")]
    tau = np.asarray(ensemble.all.inverse(*states), dtype=np.float64)
    return tau, ensemble.uncertainties(tau.std(axis=0))


def uncertainty_threshold(ensemble: EnsembleDynamics, arrays: dict[str, np.ndarray], quantile: float = 0.99):
    """The supervisor's threshold from in-domain data: the ``quantile`` of the ensemble's
    single-state tau uncertainty (``EnsembleDynamics.uncertainty``) over the states of ``arrays``
    (``q, qd, qdd`` ``[B, n]``), from one batched all-seeds evaluation."""
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile}")
    return float(np.quantile(_seed_torques(ensemble, arrays)[1], quantile))


def tolerance_threshold(
    ensemble: EnsembleDynamics, arrays: dict[str, np.ndarray], tau_tolerance, top: float = 0.1
) -> float:
    """The supervisor's threshold from labelled in-domain data and a tolerated torque error: the
    uncertainty (``EnsembleDynamics.uncertainty``) at which the in-domain calibration expects the
    seeds' mean torque to be off by ``tau_tolerance [n]`` (N m) on some joint.

    At the states of ``arrays`` (``q, qd, qdd, tau [B, n]``, held out from training), per state the
    uncertainty ``u`` and the error ``e = max_j |mean_j - tau_j| / tau_tolerance_j``; the error per
    unit of uncertainty ``k = mean(e) / mean(u)`` over the ``top`` fraction of the states with the
    largest ``u`` (there the error is the model's, not the labels' noise floor); returns ``1 / k``.
    It assumes the error keeps growing in proportion to the spread out of the domain."""
    if not 0.0 < top <= 1.0:
        raise ValueError(f"top must be in (0, 1], got {top}")
    tol = np.broadcast_to(np.asarray(tau_tolerance, dtype=np.float64), (ensemble.n_dof,))
    if not np.all(np.isfinite(tol) & (tol > 0)):
        raise ValueError(f"tau_tolerance must be positive numbers (N m), got {tau_tolerance!r}")
    tau, u = _seed_torques(ensemble, arrays)
    e = (np.abs(tau.mean(axis=0) - np.asarray(arrays["tau"], dtype=np.float64)) / tol).max(axis=-1)
    ok = np.isfinite(u) & np.isfinite(e)
    if ok.sum() < 2:
        raise ValueError("tolerance_threshold needs at least 2 states with a finite spread and error")
    u, e = u[ok], e[ok]
    sel = np.argsort(u)[-max(2, int(round(top * u.size))) :]
    k = e[sel].mean() / max(u[sel].mean(), np.finfo(np.float64).tiny)
    return float(1.0 / k)
