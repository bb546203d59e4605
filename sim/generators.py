"""Data-set generators: uniform samples, the character set (shipped and re-derived), and test
trajectories (unactuated releases, fixed torque profiles) for every system.

All labels come from a system's ground truth (:class:`sim.newton_system.NewtonSystem`): H, c, g,
the inertial torque m = H qdd, the momentum p = H qd and its derivative pdot = H qdd + Hdot qd.
Hdot qd uses the closed-form dH/dq where the robot has one (pendulum2, cartpole, furuta), and a
central difference of Newton's H along qd otherwise (≈1e-4 relative: float32 H).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import make_interp_spline

from sim.datasets import CHARACTER_TEST_LETTERS, UNITS, Dataset, shipped_path
from sim.errors import ArgumentError, DatasetError

KINDS = ("uniform", "character", "release", "torque-profile", "uniform-test")
DEFAULT_SAMPLES = {"uniform": 100_000, "release": 3, "torque-profile": 3}  # samples or trajectories


def _hdot_qd(system, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Hdot qd ``[B, n]`` with Hdot = Σ_k ∂H/∂q_k qd_k."""
    analytic = system.analytic()
    if analytic is not None:
        return np.einsum("bijk,bk,bj->bi", analytic.dH(q), qd, qd)
    h = 1e-3
    dh = (system.mass_matrix(q + h * qd) - system.mass_matrix(q - h * qd)) / (2 * h)
    return np.einsum("bij,bj->bi", dh, qd)


def label_samples(system, q: np.ndarray, qd: np.ndarray, *, qdd=None, tau=None) -> dict[str, np.ndarray]:
    """All arrays of a sample set from ``(q, qd)`` and either ``qdd`` or ``tau`` (``[N, n]``)."""
    t = system.terms(q, qd)
    H, c, g = t["H"], t["c"], t["g"]
    friction = system.friction(qd)
    if qdd is None:
        qdd = np.linalg.solve(H, (tau - c - g - friction)[..., None])[..., 0]
    m = np.einsum("bij,bj->bi", H, qdd)
    if tau is None:
        tau = m + c + g + friction
    p = np.einsum("bij,bj->bi", H, qd)
    pdot = m + _hdot_qd(system, q, qd)
    return {"q": q, "qd": qd, "qdd": qdd, "tau": tau, "m": m, "c": c, "g": g, "H": H, "p": p, "pdot": pdot}


def _meta(system, generator: str, seed, dt, split: str, **extra) -> dict:
    return {
        "system": system.name,
        "dt": dt,
        "generator": generator,
        "seed": seed,
        "units": UNITS,
        "split": split,
        **extra,
    }


def _state_box(system) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampling box: q limits (±π for continuous joints), velocity and torque ranges.

    Raises DatasetError naming a non-continuous joint without finite position limits (e.g. an
    unlimited prismatic joint of a robot file), or a joint without finite velocity/torque ranges.
    """
    lim = np.array(system.q_limits, dtype=np.float64)
    lim[system.continuous] = [-np.pi, np.pi]
    for j, name in enumerate(system.joint_names):
        if not np.isfinite(lim[j]).all():
            raise DatasetError(f"{system.name}: joint {name!r} has no position range to sample (give limits)")
        if not (np.isfinite(system.qd_limits[j]) and np.isfinite(system.tau_limits[j])):
            raise DatasetError(f"{system.name}: joint {name!r} has no finite velocity or torque range")
    return lim, system.qd_limits, system.tau_limits


def uniform(
    system, samples: int = 100_000, seed: int = 0, qdd_limits=None, beyond: float | None = None
) -> Dataset:
    """i.i.d. samples uniform over the state domain: q in the joint box (±π continuous), qd in
    ``±qd_limits``, and either tau in ``±tau_limits`` (0 on passive joints) with qdd from forward
    dynamics (the default), or - given ``qdd_limits [n]`` (rad/s^2 or m/s^2) - qdd uniform in
    ``±qdd_limits`` with tau from inverse dynamics (fully actuated systems only: a passive joint
    would need a non-zero torque).

    ``beyond`` (> 1): an out-of-domain set for the same box -- qd and tau (or qdd) uniform in
    ``±beyond`` times their ranges, keeping only samples with at least one of them outside the
    1x box (positions stay in the joint box: a joint's limits are physical)."""
    if samples <= 0:
        raise DatasetError(f"samples must be positive, got {samples}")
    if beyond is not None and not beyond > 1.0:
        raise DatasetError(f"beyond must be a factor > 1, got {beyond}")
    rng = np.random.default_rng(seed)
    qlim, qdlim, taulim = _state_box(system)
    n = system.n_dof
    if qdd_limits is not None:
        qddlim = np.asarray(qdd_limits, dtype=np.float64)
        if qddlim.shape != (n,) or not np.all(np.isfinite(qddlim) & (qddlim > 0)):
            raise DatasetError(f"qdd_limits must be {n} positive numbers, got {qdd_limits!r}")
        if not np.all(system.actuated):
            raise DatasetError(f"{system.name} has passive joints: sample tau, not qdd")
    last = qddlim if qdd_limits is not None else taulim  # the third sampled quantity's range
    f = 1.0 if beyond is None else float(beyond)
    q, qd, x = np.zeros((0, n)), np.zeros((0, n)), np.zeros((0, n))
    while len(q) < samples:  # one draw without `beyond`; rejection of the inner box with it
        q_k = rng.uniform(qlim[:, 0], qlim[:, 1], (samples, n))
        qd_k = rng.uniform(-f * qdlim, f * qdlim, (samples, n))
        x_k = rng.uniform(-f * last, f * last, (samples, n))
        keep = (
            np.ones(samples, bool)
            if beyond is None
            else ((np.abs(qd_k) > qdlim) | (np.abs(x_k) > last)).any(1)
        )
        q, qd, x = (np.concatenate([a, b[keep]])[:samples] for a, b in ((q, q_k), (qd, qd_k), (x, x_k)))
    ranges = {"q": qlim.tolist(), "qd": (-qdlim).tolist() + qdlim.tolist()}
    if beyond is not None:
        ranges["beyond"] = f
    if qdd_limits is None:
        arrays = label_samples(system, q, qd, tau=x)
        ranges["tau_abs_max"] = taulim.tolist()
    else:
        arrays = label_samples(system, q, qd, qdd=x)
        ranges["qdd_abs_max"] = qddlim.tolist()
    return Dataset(arrays, _meta(system, "uniform", seed, None, "train", ranges=ranges))


def character(system=None, rate_hz: float | None = None) -> Dataset:
    """The paper's character set (20 letters, 25 Hz), with the paper's test letters e, q, v.

    ``rate_hz=None`` returns the shipped data as is (finite-difference qd, qdd). Otherwise each
    letter's q(t) is fitted by a quintic interpolating spline and re-sampled at ``rate_hz`` with
    analytic derivatives, and tau and its components are recomputed with ``system``'s ground truth
    (default ``pendulum2``), so the data carry no finite-difference error.
    """
    with np.load(shipped_path("character_trajectories.npz")) as f:
        raw = {k: f[k] for k in f.files}
    labels = raw["labels"].astype(str)
    traj = raw["traj_id"].astype(np.int64)
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ArgumentError(f"rate_hz must be a positive finite number (Hz), got {rate_hz}")
    if rate_hz is None:
        arrays = {
            "q": raw["qp"], "qd": raw["qv"], "qdd": raw["qa"], "tau": raw["tau"], "m": raw["m"],
            "c": raw["c"], "g": raw["g"], "H": raw["mass_matrix"], "p": raw["p"], "pdot": raw["pdot"],
            "t": raw["t"], "traj_id": traj,
        }  # fmt: skip
        dt, generator = 0.04, "character"
    else:
        if system is None:
            from sim import load_system

            system = load_system("pendulum2")
        arrays, traj = _rederive_character(system, raw, traj, rate_hz)
        dt, generator = 1.0 / rate_hz, "character-rederived"
    arrays["test"] = np.isin(labels[traj], CHARACTER_TEST_LETTERS)
    meta = {
        "system": "pendulum2",
        "dt": dt,
        "generator": generator,
        "seed": None,
        "units": UNITS,
        "split": "train+test",
        "labels": labels.tolist(),
        "test_letters": list(CHARACTER_TEST_LETTERS),
        "source": "DeLaN reference repository (MIT, (c) 2020 Michael Lutter); UCI Character Trajectories",
    }
    return Dataset({k: np.asarray(v) for k, v in arrays.items()}, meta)


def _rederive_character(system, raw: dict, traj: np.ndarray, rate_hz: float):
    qs, qds, qdds, ts, ids = [], [], [], [], []
    for k in np.unique(traj):
        sel = traj == k
        t = raw["t"][sel]
        spline = make_interp_spline(t, raw["qp"][sel], k=5)
        grid = np.arange(0.0, t[-1] + 1e-12, 1.0 / rate_hz)
        qs.append(spline(grid))
        qds.append(spline.derivative(1)(grid))
        qdds.append(spline.derivative(2)(grid))
        ts.append(grid)
        ids.append(np.full(grid.shape, k))
    q, qd, qdd = np.concatenate(qs), np.concatenate(qds), np.concatenate(qdds)
    arrays = label_samples(system, q, qd, qdd=qdd)
    ids = np.concatenate(ids)
    arrays.update(t=np.concatenate(ts), traj_id=ids)
    return arrays, ids


def uniform_test_trajectories() -> Dataset:
    """The paper's three published unactuated test trajectories (pendulum2, 8 s at 50 Hz)."""
    with np.load(shipped_path("uniform_test_trajectories.npz")) as f:
        raw = {k: f[k] for k in f.files}
    div = raw["divider"].astype(np.int64)
    n_samples = raw["q"].shape[0]
    traj = np.searchsorted(div[1:], np.arange(n_samples), side="right")
    dt = float(raw["dt"])
    t = (np.arange(n_samples) - div[traj]) * dt
    from sim import load_system

    system = load_system("pendulum2")
    arrays = label_samples(system, raw["q"], raw["qd"], tau=raw["tau"])
    arrays.update(t=t, traj_id=traj, test=np.ones(n_samples, dtype=bool))
    meta = _meta(system, "uniform-test", None, dt, "test", source="DeLaN reference repository (MIT)")
    return Dataset(arrays, meta)


def _trajectories(system, q0, qd0, tau, dt_sim: float, every: int, generator: str, seed: int) -> Dataset:
    """Simulate ``tau [B, T, n]`` at ``dt_sim`` and keep every ``every``-th state as samples."""
    q, qd = system.simulate(q0, qd0, tau, dt_sim)
    keep = np.arange(0, tau.shape[1], every)
    b, n = q0.shape
    qk, qdk, tk = q[:, keep].reshape(-1, n), qd[:, keep].reshape(-1, n), tau[:, keep].reshape(-1, n)
    arrays = label_samples(system, qk, qdk, tau=tk)
    arrays["t"] = np.tile(keep * dt_sim, b)
    arrays["traj_id"] = np.repeat(np.arange(b), keep.size)
    arrays["test"] = np.ones(b * keep.size, dtype=bool)
    return Dataset(arrays, _meta(system, generator, seed, every * dt_sim, "test", dt_sim=dt_sim))


def release(system, n_traj: int = 3, duration: float = 2.0, dt: float = 0.02, seed: int = 0,
            dt_sim: float = 0.002, from_rest: bool = True) -> Dataset:  # fmt: skip
    """Unactuated releases (tau = 0) from random positions (at rest, or with random velocity)."""
    rng = np.random.default_rng(seed)
    qlim, qdlim, _ = _state_box(system)
    n = system.n_dof
    q0 = rng.uniform(0.5 * qlim[:, 0], 0.5 * qlim[:, 1], (n_traj, n))
    qd0 = np.zeros((n_traj, n)) if from_rest else rng.uniform(-0.2 * qdlim, 0.2 * qdlim, (n_traj, n))
    steps = int(round(duration / dt_sim))
    every = max(1, int(round(dt / dt_sim)))
    return _trajectories(system, q0, qd0, np.zeros((n_traj, steps, n)), dt_sim, every, "release", seed)


def torque_profile(system, n_traj: int = 3, duration: float = 2.0, dt: float = 0.02, seed: int = 0,
                   dt_sim: float = 0.002) -> Dataset:  # fmt: skip
    """Fixed sinusoidal torque profiles on the actuated joints (30 % of the limit, random 0.2–1 Hz)."""
    rng = np.random.default_rng(seed)
    n = system.n_dof
    steps = int(round(duration / dt_sim))
    t = np.arange(steps) * dt_sim
    freq = rng.uniform(0.2, 1.0, (n_traj, 1, n))
    phase = rng.uniform(0, 2 * np.pi, (n_traj, 1, n))
    amp = 0.3 * system.tau_limits * system.actuated
    tau = amp * np.sin(2 * np.pi * freq * t[None, :, None] + phase)
    every = max(1, int(round(dt / dt_sim)))
    q0 = np.zeros((n_traj, n))
    return _trajectories(system, q0, q0.copy(), tau, dt_sim, every, "torque-profile", seed)


def _check_count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ArgumentError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_generate_args(kind: str, samples: int | None, seed: int, rate_hz: float | None) -> int | None:
    """Check the arguments of :func:`generate` without generating anything; returns the number of
    samples or trajectories the kind will make (None for the fixed-size sets)."""
    if kind not in KINDS:
        raise DatasetError(f"unknown data set kind {kind!r}; known kinds: {', '.join(KINDS)}")
    _check_count("seed", seed, 0)
    if samples is not None:
        if kind not in DEFAULT_SAMPLES:
            raise ArgumentError(f"the {kind} set has a fixed size: samples does not apply")
        samples = _check_count("samples", samples)
    if rate_hz is not None:
        if kind != "character":
            raise ArgumentError(f"rate_hz applies to the character set only, not to {kind}")
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ArgumentError(f"rate_hz must be a positive finite number (Hz), got {rate_hz}")
    return DEFAULT_SAMPLES.get(kind) if samples is None else samples


def generate(
    system, kind: str, samples: int | None = None, seed: int = 0, rate_hz: float | None = None
) -> Dataset:
    """Dispatch for the CLI: ``kind`` in :data:`KINDS`; ``samples`` = samples (uniform) or
    trajectories (release, torque-profile), default :data:`DEFAULT_SAMPLES`; ``seed`` >= 0;
    ``rate_hz`` re-derives the character set.

    Raises DatasetError (unknown kind, a kind the system has no data for) or ArgumentError (a
    parameter out of range, or one the kind does not use: nothing is silently ignored).
    """
    n = check_generate_args(kind, samples, seed, rate_hz)
    if kind == "uniform":
        return uniform(system, n, seed)
    if kind == "character":
        if system.name != "pendulum2":
            raise DatasetError(f"the character set exists for pendulum2 only, not {system.name!r}")
        return character(system, rate_hz=rate_hz)
    if kind == "uniform-test":
        if system.name != "pendulum2":
            raise DatasetError(f"the uniform test trajectories exist for pendulum2 only, not {system.name!r}")
        return uniform_test_trajectories()
    if kind == "release":
        return release(system, n_traj=n, seed=seed)
    return torque_profile(system, n_traj=n, seed=seed)
