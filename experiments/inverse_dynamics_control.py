"""The paper's inverse-dynamics-control experiment (Sec. 5.4) on the emulated 4-DoF Barrett WAM.

``run(out_dir, quick=...)``:

1. **collect** ``collect_s`` seconds of cosine-trajectory tracking at velocity scale 1x through the
   HIL emulator (torque actuator, motor-side encoders behind ~40:1 cable drives, joint stiction,
   2 ms loop), with the PD + inverse-dynamics controller on the nominal model, recorded to MCAP;
2. **pipeline**: zero-phase filter + finite differences (:func:`hil_emulator.pipeline.mcap_to_dataset`);
3. **train / fit**: ``analytic`` (the nominal rigid-body model = the plant's ground truth, no fit),
   ``sysid`` (least squares on the RNEA regressor with viscous + Coulomb friction, ridge toward the
   nominal parameters), ``ffnn`` and ``delan`` (structured Lagrangian with friction), S seeds stacked;
4. **track** the *test* reference (per-joint frequencies differ from the training one, as in the
   paper) at velocity scales 1x..4x with each model; tracking MSE (rad²) per scale and model over
   ``seeds`` seeds (hardware noise seed; learned models use trained seed k). With two or more DeLaN
   seeds also ``delan-ensemble`` (the controller on the seeds' mean) and ``delan-supervised`` (the
   same under :class:`~hil_emulator.supervisor.UncertaintySupervisor`: it holds position once the
   seeds' torque spread predicts, by its calibration on the 1x test split, a torque error that would
   move the PD loop's equilibrium by ``SUPERVISOR_TOLERANCE_RAD`` on some joint), likewise
   ``ffnn-ensemble`` and ``ffnn-supervised``, with the time spent in the fallback per scale.
5. **calibrate** (two or more seeds): does the seeds' torque spread flag where a learned model is
   wrong? AUROC of the spread for the top-10 % torque errors of the seeds' mean, per model, on the
   1x test split and on recordings of the test reference at 2x..4x (:func:`calibration_by_scale`).

Model violation (``violations``): ``"motor_encoder"`` -- the encoders sit on the motor side of a
compliant cable drive, so the controller sees ``q_m = q + tau / K_cable`` (quasi-static cable
stretch, :class:`MotorSideLink`; ``K_cable`` per joint in :data:`CABLE_STIFFNESS`). Data, training and
tracking are redone under it; tracking MSE is reported on the motor side (what the robot measures)
and on the joint side (what the task needs).

The plant is the WAM's float64 rigid-body model (:func:`sim.rigid_body.rigid_body_model`: the kinematic
tree of its Newton model, validated against Newton in ``tests/test_sim_rigid_body.py``), integrated
through captured Warp graphs (the emulator runs faster than real time); the same model is the
``analytic`` controller model. ``sysid`` is :func:`experiments.control_training.fit_sysid` on the tree
regressor, rows weighted by 1 / std of each joint's torque.

Writes ``metrics.json``, ``report.md``, ``tracking_mse.png``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from experiments.control_training import fit_sysid, train_delan, train_ffnn
from experiments.progress import Report, Steps, no_report
from hil_emulator.controllers import CosineReference
from learners.ensemble import EnsembleDynamics, calibrate_sets, tolerance_threshold
from learners.metrics import PASSIVE_VAR_FLOOR, tau_nmse
from sim.outputs import write_text_atomic

MODELS = ("analytic", "sysid", "ffnn", "delan")
SCALES = (1.0, 2.0, 3.0, 4.0)
VIOLATIONS = ("none", "motor_encoder")
CABLE_STIFFNESS = (1500.0, 1500.0, 800.0, 500.0)  # N m / rad at the joint (chosen; cable-drive order)
DEADLINE_POLICY = "log"  # late results are applied and counted (outcomes independent of machine load)
SKIP_S = 0.5  # s: tracking error counted after this (initial transient)
# the supervisor holds once the seeds' spread, calibrated on the 1x test split, predicts a torque error
# that would move the PD loop's equilibrium by this much on some joint (tolerance Kp * this, N m)
SUPERVISOR_TOLERANCE_RAD = 0.05


def reference(kind: str, scale: float = 1.0) -> CosineReference:
    """``kind`` "train" or "test": cosine per joint (+ a small chirp), time-scaled by ``scale``
    (velocity x scale, acceleration x scale²). At 4x the nominal feed-forward stays below 70 % of the
    torque limits and the velocity below 2.5 rad/s (safety limit 3 rad/s) over 6 s."""
    f = {"train": (0.20, 0.25, 0.22, 0.28), "test": (0.18, 0.27, 0.24, 0.26)}[kind]
    return CosineReference(
        center=np.array([0.0, 0.2, 0.0, 1.4]),
        amplitude=np.array([0.2, 0.15, 0.3, 0.3]),
        freq_hz=np.asarray(f) * scale,
        chirp_hz_per_s=np.full(4, 0.002) * scale * scale,
    )


class MotorSideLink:
    """A sensor block around a :class:`hil_emulator.blocks.SensorLink`: the encoder sees
    ``q + tau / K`` with ``tau`` the plant's ``tau`` port, the actuator torque applied over the last
    tick (cable stretch under load, quasi-static). Ports: ``q``, ``qd``, ``tau`` ``[n]`` -> the link's."""

    inputs = ("q", "qd", "tau")
    outputs = ("delivered", "stamp_ns", "counts", "y")

    def __init__(self, link, stiffness):
        self.link = link
        self.k_inv = 1.0 / np.asarray(stiffness, dtype=np.float64)

    @property
    def state(self):
        return self.link.state

    def reset(self) -> dict:
        return self.link.reset()

    def update(self, tick: int, inputs) -> dict:
        q = inputs["q"] + inputs["tau"] * self.k_inv
        return self.link.update(tick, {"q": q, "qd": inputs["qd"]})


@dataclass
class IdPreset:
    name: str
    collect_s: float = 60.0
    eval_s: float = 6.0
    seeds: int = 5
    model_seeds: int = 5
    epochs: dict = field(default_factory=lambda: {"ffnn": 400, "delan": 400})
    width: int = 128
    lr: float = 3e-3
    batch_size: int = 512
    train_stride: int = 2
    scales: tuple = SCALES
    violations: tuple = VIOLATIONS
    latency_steps: int = 2000  # controller steps timed per model


def full_preset(seeds: int = 5) -> IdPreset:
    return IdPreset("full", seeds=seeds, model_seeds=seeds)


def quick_preset(seeds: int = 2) -> IdPreset:
    return IdPreset(
        "quick",
        collect_s=24.0,
        eval_s=4.0,
        seeds=seeds,
        model_seeds=seeds,
        epochs={"ffnn": 200, "delan": 200},
        width=64,
        lr=5e-3,
        batch_size=256,
        train_stride=4,
    )


def _hardware(system, seed: int, violation: str):
    from hil_emulator.emulator import default_hardware

    hw = default_hardware(system, seed=seed, noise=True)
    # saturate commands at the torque limits instead of faulting (libbarrett's default), so that a
    # model whose feed-forward exceeds them at high velocity scales yields a tracking error, not a stop
    hw.safety.stop_on_command_limit = False
    if violation == "motor_encoder":
        hw.link = MotorSideLink(hw.link, CABLE_STIFFNESS)
    return hw


def _controller(model, hw, ref):
    from hil_emulator.controllers import InverseDynamicsController

    return InverseDynamicsController(model, hw.actuator.law, ref)


def collect(
    system,
    plant,
    preset: IdPreset,
    path: Path,
    violation: str,
    seed: int = 0,
    kind: str = "train",
    scale: float = 1.0,
) -> tuple[dict, dict]:
    """One recording with the nominal model's controller on reference ``kind`` at velocity
    ``scale`` (default: the training data, ``collect_s`` at 1x; other references: ``eval_s``);
    returns the pipeline's arrays and info."""
    from hil_emulator.emulator import run_episode
    from hil_emulator.mcap_io import McapLogWriter
    from hil_emulator.pipeline import mcap_to_dataset

    path.parent.mkdir(parents=True, exist_ok=True)
    ref = reference(kind, scale)
    duration = preset.collect_s if (kind, scale) == ("train", 1.0) else preset.eval_s
    hw = _hardware(system, seed, violation)
    q0 = ref(0.0)[0]
    meta = {
        "run": {
            "system": "wam4",
            "controller": "id",
            "model": "analytic",
            "seed": str(seed),
            "violation": violation,
            "reference": f"{kind} {scale:g}x",
            "duration_s": str(duration),
        }
    }
    with McapLogWriter(path, metadata=meta) as w:
        res = run_episode(
            system,
            _controller(plant, hw, ref),
            hw,
            duration,
            plant_model=plant,
            writer=w,
            q0=q0,
            deadline_policy=DEADLINE_POLICY,
        )
    arrays, _ = mcap_to_dataset(path)
    arrays = {k: np.ascontiguousarray(arrays[k]) for k in ("q", "qd", "qdd", "tau")}
    return arrays, {"recorded_s": res.duration_s, "stop": res.stop_reason, "samples": len(arrays["q"])}


def _supervised(stack, train: dict, test: dict) -> tuple[list, tuple]:
    """The seeds of ``stack`` as one ensemble (uncertainty in units of the training torques' std) and
    the supervisor's (ensemble, threshold): :func:`learners.ensemble.tolerance_threshold` on the 1x
    test split for a torque tolerance of ``WAM_KP * SUPERVISOR_TOLERANCE_RAD``."""
    from hil_emulator.controllers import WAM_KP

    ens = EnsembleDynamics(stack, tau_scale=np.std(train["tau"], axis=0))
    tol = np.asarray(WAM_KP) * SUPERVISOR_TOLERANCE_RAD
    return [ens], (ens, tolerance_threshold(ens, test, tol))


def calibration_by_scale(
    system, plant, preset: IdPreset, out: Path, violation: str, stacks: dict, test_1x: dict
) -> dict:
    """Is a learned model's seed spread a warning where it is wrong? Per stacked model of ``stacks``
    (S >= 2 seeds): the spread-error calibration of the torque (:func:`learners.ensemble.
    evaluate_ensemble`: AUROC of the spread for the top-10 % errors, Spearman) on the 1x test split
    (in domain), on a recording of the test reference at each higher scale (out of domain: the
    paper's velocity extrapolation) and on the 1x split mixed with it, all in the 1x split's unit."""
    sets = {"1x": test_1x}
    for scale in preset.scales:
        if scale != 1.0:
            path = out / "data" / f"wam4_{violation}_test_{scale:g}x.mcap"
            sets[f"{scale:g}x"], _ = collect(
                system, plant, preset, path, violation, seed=1, kind="test", scale=scale
            )
    mixed = {f"1x+{k}": ("1x", k) for k in sets if k != "1x"}
    keep = ("samples", "auroc", "spearman", "mean_spread", "mean_error", "ensemble_error")
    res: dict = {}
    for name, model in stacks.items():  # the WAM is fully actuated: no variance floor
        cal = calibrate_sets(model, sets, mixed)["tau"]
        res[name] = {k: {m: v for m, v in c.items() if m in keep} for k, c in cal.items()}
    return res


def track(
    system,
    plant,
    model,
    scale: float,
    seed: int,
    preset: IdPreset,
    violation: str,
    threshold: float | None = None,
) -> dict:
    """Track the test reference at ``scale``; MSE (rad², mean over joints) motor- and joint-side.
    ``threshold``: ``model`` is an ensemble (:class:`learners.ensemble.EnsembleDynamics`) and an
    :class:`~hil_emulator.supervisor.UncertaintySupervisor` with this threshold holds the position
    (PD) once its spread passes it; ``fallback_s`` is the time spent in the fallback."""
    from hil_emulator.blocks import DT
    from hil_emulator.controllers import WAM_KD, WAM_KP
    from hil_emulator.emulator import run_episode
    from hil_emulator.supervisor import UncertaintySupervisor, fallback_s

    ref = reference("test", scale)
    hw = _hardware(system, 1000 + seed, violation)
    ctl = _controller(model, hw, ref)
    if threshold is not None:
        ctl = UncertaintySupervisor(ctl, model, threshold, hw.actuator.law, "hold", WAM_KP, WAM_KD)
    res = run_episode(
        system,
        ctl,
        hw,
        preset.eval_s,
        plant_model=plant,
        q0=ref(0.0)[0],
        deadline_policy=DEADLINE_POLICY,
    )
    t = np.arange(res.q.shape[0]) * 2e-3
    qr = np.stack([ref(ti)[0] for ti in t])
    keep = t >= SKIP_S
    if keep[:-1].sum() < 2:  # stopped inside the transient: count what ran
        keep[:] = True
    e_joint = (res.q - qr)[keep]
    out = {
        "mse_joint": float((e_joint**2).mean()),
        "stop_reason": res.stop_reason,
        "latency_p50_us": res.latency["p50_us"],
        "latency_p99_us": res.latency["p99_us"],
        "deadline_misses": res.deadline_misses,
        "completed_s": res.duration_s,
    }
    if violation == "motor_encoder":
        tau = np.zeros_like(res.q[:-1])
        tau[:, list(hw.actuator.joints)] = res.u
        qm = res.q[:-1] + tau / np.asarray(CABLE_STIFFNESS)
        out["mse_motor"] = float(((qm - qr[:-1])[keep[:-1]] ** 2).mean())
    else:
        out["mse_motor"] = out["mse_joint"]
    if res.stop_reason is not None:  # a safety stop counts as a failed run (MSE over what ran)
        out["mse_joint_note"] = "safety stop"
    if threshold is not None:
        out["fallback_s"] = fallback_s(res.events, res.ticks, DT)
    return out


def step_latency(model, n: int = 2000) -> dict:
    """Controller-step latency of the ID controller with ``model`` on a recorded-like sample stream:
    wall (perf_counter_ns) and on-CPU (thread_time_ns) percentiles in µs."""
    from sim import load_system

    system = load_system("wam4")
    hw = _hardware(system, 0, "none")
    ref = reference("test", 2.0)
    ctl = _controller(model, hw, ref)
    wall, cpu = [], []
    for k in range(n):
        q = ref(k * 2e-3)[0] + 1e-3 * np.sin(np.arange(4) + k)
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        ctl.step(k * 2_000_000, q)
        wall.append(time.perf_counter_ns() - t0)
        cpu.append(time.thread_time_ns() - c0)
    w, c = np.asarray(wall) / 1e3, np.asarray(cpu) / 1e3
    return {
        "wall_p50_us": float(np.percentile(w, 50)),
        "wall_p99_us": float(np.percentile(w, 99)),
        "cpu_p50_us": float(np.percentile(c, 50)),
        "cpu_p99_us": float(np.percentile(c, 99)),
        "n": n,
    }


def _stats(xs):
    xs = [x for x in xs if x is not None]
    return {"mean": float(np.mean(xs)), "std": float(np.std(xs)), "per_seed": xs} if xs else None


def run(
    out_dir,
    quick: bool = False,
    seeds: int | None = None,
    violations=None,
    progress: bool = True,
    preset: IdPreset | None = None,
    models=MODELS,
    report: Report = no_report,
) -> dict:
    """Run the experiment into ``out_dir``; returns the metrics (also written to metrics.json).
    ``report`` receives the progress (:mod:`experiments.progress`)."""
    import torch

    from sim import load_system
    from sim.rigid_body import rigid_body_model

    torch.set_num_threads(1)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if preset is None:
        preset = quick_preset() if quick else full_preset()
        if seeds is not None:
            preset.seeds = preset.model_seeds = seeds
    if violations is not None:
        preset.violations = tuple(violations)
    system = load_system("wam4")
    plant = rigid_body_model(system)
    t_start = time.perf_counter()
    metrics: dict = {"settings": asdict(preset), "variants": {}, "timings_s": {}}

    def log(msg):
        if progress:
            print(f"[id-control {time.perf_counter() - t_start:6.1f}s] {msg}", flush=True)

    costs = {"collect and fit": 2.0, "track": 1.0}  # relative, from the quick preset's timings
    steps = Steps(report, {f"{v}: {k}": c for v in preset.violations for k, c in costs.items()})
    for violation in preset.violations:
        t0 = time.perf_counter()
        steps.start(f"{violation}: collect and fit")
        train, info = collect(system, plant, preset, out / "data" / f"wam4_{violation}.mcap", violation)
        cut = int(0.8 * len(train["q"]))
        test = {k: v[cut:] for k, v in train.items()}
        train = {k: v[:cut] for k, v in train.items()}
        sub = {k: v[:: preset.train_stride] for k, v in train.items()}
        log(f"{violation}: collected {info['recorded_s']:.0f} s, {len(train['q'])} train samples")
        fitted: dict = {"analytic": [plant]}
        supervised: dict = {}  # name: (ensemble, threshold)
        if "sysid" in models:
            fitted["sysid"] = [fit_sysid("wam4", train, joint_weights="std").dynamics(0)]
        if "ffnn" in models:
            ff, _ = train_ffnn(
                "wam4",
                sub,
                range(preset.model_seeds),
                preset.epochs["ffnn"],
                width=preset.width,
                lr=preset.lr,
                batch_size=preset.batch_size,
            )
            fitted["ffnn"] = [ff.dynamics(k) for k in range(preset.model_seeds)]
            if preset.model_seeds >= 2:
                fitted["ffnn-ensemble"], supervised["ffnn-supervised"] = _supervised(ff, train, test)
        if "delan" in models:
            dl, _ = train_delan(
                "wam4",
                sub,
                range(preset.model_seeds),
                preset.epochs["delan"],
                width=preset.width,
                lr=preset.lr,
                batch_size=preset.batch_size,
            )
            fitted["delan"] = [dl.dynamics(k) for k in range(preset.model_seeds)]  # the Warp path
            if preset.model_seeds >= 2:  # the seeds as one ensemble, and supervised by its spread
                fitted["delan-ensemble"], supervised["delan-supervised"] = _supervised(dl, train, test)
        stacks = {"delan": dl} if "delan" in models else {}
        stacks |= {"ffnn": ff} if "ffnn" in models else {}
        calib = {}
        if preset.model_seeds >= 2 and stacks:
            calib = calibration_by_scale(system, plant, preset, out, violation, stacks, test)
        t_fit = time.perf_counter() - t0
        log(f"{violation}: models fitted ({t_fit:.0f} s incl. collection and calibration)")
        fit = {m: _stats([tau_nmse(x, test, PASSIVE_VAR_FLOOR) for x in ms]) for m, ms in fitted.items()}
        steps.finish(f"{violation}: collect and fit")
        steps.start(f"{violation}: track")
        res: dict = {}
        t0 = time.perf_counter()
        entries = {m: (ms, None) for m, ms in fitted.items()}
        entries.update({m: ([ens], thr) for m, (ens, thr) in supervised.items()})
        for m, (ms, thr) in entries.items():
            res[m] = {}
            for scale in preset.scales:
                runs = [
                    track(system, plant, ms[s % len(ms)], scale, s, preset, violation, thr)
                    for s in range(preset.seeds)
                ]
                res[m][f"{scale:g}x"] = {
                    "mse_joint": _stats([r["mse_joint"] for r in runs]),
                    "mse_motor": _stats([r["mse_motor"] for r in runs]),
                    "safety_stops": sum(r["stop_reason"] is not None for r in runs),
                    "stop_reasons": [r["stop_reason"] for r in runs if r["stop_reason"]],
                    "latency_p99_us": max(r["latency_p99_us"] for r in runs),
                    "latency_p50_us": float(np.median([r["latency_p50_us"] for r in runs])),
                    "deadline_misses": sum(r["deadline_misses"] for r in runs),
                }
                if thr is not None:
                    res[m][f"{scale:g}x"]["fallback_s"] = _stats([r["fallback_s"] for r in runs])
                    res[m][f"{scale:g}x"]["threshold"] = thr
                    res[m][f"{scale:g}x"]["tolerance_rad"] = SUPERVISOR_TOLERANCE_RAD
            log(
                f"{violation}/{m}: "
                + ", ".join(f"{k} {v['mse_motor']['mean']:.2e}" for k, v in res[m].items())
            )
        metrics["variants"][violation] = {
            "tracking": res,
            "fit_tau_nmse_test": fit,
            "calibration": calib,
            "data": info,
        }
        metrics["timings_s"][violation] = {"collect_fit": t_fit, "track": time.perf_counter() - t0}
        steps.finish(f"{violation}: track")
        if violation == preset.violations[0] and "delan" in fitted:
            n_lat = preset.latency_steps
            metrics["latency"] = {
                "delan": step_latency(fitted["delan"][0], n_lat),
                "analytic": step_latency(plant, n_lat),
                "deadline_us": 2000.0,
            }
            if "ffnn" in fitted:
                metrics["latency"]["ffnn"] = step_latency(fitted["ffnn"][0], n_lat)
            if "delan-ensemble" in fitted:
                metrics["latency"]["delan-ensemble"] = step_latency(fitted["delan-ensemble"][0], n_lat)
    metrics["findings"] = findings(metrics)
    metrics["timings_s"]["total"] = time.perf_counter() - t_start
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2, default=float))
    from experiments.control_report import id_figure, id_report

    id_figure(out, metrics)
    write_text_atomic(out / "report.md", id_report(metrics))
    log(f"done -> {out}")
    return metrics


def findings(metrics: dict) -> dict:
    """The paper's qualitative checks on the nominal variant: DeLaN extrapolates better than the FF-NN
    (ratio of MSE at the highest scale to MSE at 1x, and the MSE at the highest scale)."""
    v = metrics["variants"].get("none")
    if v is None or "delan" not in v["tracking"] or "ffnn" not in v["tracking"]:
        return {}
    tr = v["tracking"]
    scales = list(tr["delan"])
    lo, hi = scales[0], scales[-1]

    def m(model, s):
        return tr[model][s]["mse_joint"]["mean"]

    out = {
        f"delan_mse_{hi}": m("delan", hi),
        f"ffnn_mse_{hi}": m("ffnn", hi),
        "delan_growth": m("delan", hi) / m("delan", lo),
        "ffnn_growth": m("ffnn", hi) / m("ffnn", lo),
        "delan_extrapolates_better_than_ffnn": bool(m("delan", hi) < m("ffnn", hi)),
        "delan_better_than_ffnn_at_train_velocity": bool(m("delan", lo) < m("ffnn", lo)),
    }
    if "sysid" in tr:
        out["sysid_extrapolates_better_than_delan"] = bool(m("sysid", hi) < m("delan", hi))
    return out
