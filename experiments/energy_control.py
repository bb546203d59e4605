"""The paper's energy-control experiment (Sec. 5.4) on the emulated Furuta pendulum and cart-pole.

``run(out_dir, quick=...)`` for each system:

1. **collect** swing-up data through the HIL emulator (quantised encoders, encoder noise, stiction,
   voltage-driven motor, 2 ms loop): the energy controller with the analytic model swings the pendulum
   up, balances it for ``balance_s`` (2 s as in the paper), then lets it fall (zero-mean random
   accelerations plus a centring term on the actuated joint for ``release_s``), and repeats, in
   ``chunk_s`` recordings until ``collect_s`` seconds are recorded (MCAP, one file per chunk);
2. **pipeline**: each recording -> zero-phase low-pass -> finite differences
   (:func:`hil_emulator.pipeline.mcap_to_dataset`); the last chunk is held out as a test set;
3. **train** system identification (:func:`experiments.control_training.fit_sysid`: least squares on
   the kinematic tree's regressor with viscous + Coulomb friction, ridge toward the nominal
   parameters) and DeLaN (:func:`experiments.control_training.train_delan`: the
   structured Lagrangian with learned friction and a torque scale, S seeds stacked); the controllers
   run each seed's ``dynamics(k)`` view (the Warp control call);
4. **swing up** with the analytic, sysid and DeLaN models on the emulator for ``seeds`` hardware
   seeds (encoder noise stream and initial pendulum angle differ per seed; DeLaN seed k uses the
   trained seed k mod S); the FF-NN is reported as not applicable (no energy: its construction of
   the energy controller raises ``EnergyNotAvailableError``, recorded verbatim).

Writes ``metrics.json`` (``{"systems": {SYSTEM: {"models": {MODEL: {...}}, "data": ..., "fit":
...}}, "latency": ..., "settings": ...}``), ``report.md`` and ``phase_portrait_<system>.png``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from experiments.control_training import fit_sysid, train_delan
from experiments.progress import Report, Steps, no_report
from hil_emulator.errors import EnergyNotAvailableError, HilConfigError, McapSchemaError
from learners.metrics import PASSIVE_VAR_FLOOR, tau_nmse
from sim.outputs import write_text_atomic

SYSTEMS = ("furuta", "cartpole")
MODELS = ("analytic", "sysid", "delan", "ffnn")
CONTINUOUS = (False, True)  # the pendulum joint gets sin/cos features
# "log": a late controller result is still applied (and counted). With "hold" the outcome would depend
# on how loaded the (shared) machine is, not on the model; deadline misses are reported either way.
DEADLINE_POLICY = "log"
TEST_FRACTION = 0.2  # held-out tail of the recorded data (model-fit metrics only)
STEP_COSTS = {"collect": 1.0, "train": 2.0, "swing-ups": 2.0}  # relative progress per system (quick preset)


@dataclass
class EnergyPreset:
    name: str
    collect_s: float = 200.0  # s of recorded data per system (the paper: ~200 s)
    chunk_s: float = 25.0  # s per recording
    balance_s: float = 2.0  # s balanced before the pendulum is released
    release_s: float = 2.0  # s of random excitation after release
    seeds: int = 10  # evaluation seeds per (system, model)
    model_seeds: int = 5  # DeLaN seeds trained (stacked)
    epochs: int = 400
    width: int = 128
    depth: int = 2
    lr: float = 3e-3
    batch_size: int = 512
    train_stride: int = 1  # use every k-th sample of the 500 Hz data for DeLaN
    eval_s: dict | None = None  # episode length per system
    latency_steps: int = 2000  # controller steps timed per model

    def __post_init__(self) -> None:
        if self.eval_s is None:
            self.eval_s = {"furuta": 10.0, "cartpole": 12.0}


def full_preset(seeds: int = 10) -> EnergyPreset:
    """The paper's ~200 s per system, 10 seeds; DeLaN width 128 (the paper's Furuta setting), 300
    epochs on every 2nd sample (not timed end to end on 2 cores: extrapolated ~1-2 h per system)."""
    return EnergyPreset("full", seeds=seeds, epochs=300, width=128, lr=3e-3, batch_size=512, train_stride=2)


def quick_preset(seeds: int = 5) -> EnergyPreset:
    return EnergyPreset(
        "quick",
        collect_s=50.0,
        chunk_s=25.0,
        seeds=seeds,
        model_seeds=min(seeds, 5),
        epochs=100,
        width=64,
        lr=5e-3,
        batch_size=256,
        train_stride=2,
    )


# ---------------------------------------------------------------------------------------------- collect


RELEASE_KP = 10.0  # 1/s²: arm centring while the pendulum falls (the arm must stay off its limits)
RELEASE_KD = 10.0  # 1/s: arm damping while the pendulum falls (the falling pendulum whips the arm)


class CollectController:
    """Swing up, balance ``balance_s``, release for ``release_s``, repeat (wraps the energy controller).

    During release the actuated joint gets ``a = -RELEASE_KP q_a - RELEASE_KD qd_a + a_rand``
    (``a_rand`` uniform in ``+-excite a_max``, redrawn every 0.1 s; ``|a| <= a_max``), realised through
    the model's ``H_00``; the inner
    controller keeps being stepped so its velocity filter stays current.
    """

    def __init__(self, inner, balance_s: float = 2.0, release_s: float = 2.0, excite: float = 0.2, seed=0):
        self.inner = inner
        self.model = inner.model
        self.balance_s, self.release_s, self.excite, self.seed = balance_s, release_s, excite, seed
        self.reset()

    def reset(self) -> None:
        """Back to the first swing-up (the :class:`hil_emulator.protocol.Controller` protocol)."""
        self.inner.reset()
        self.rng = np.random.default_rng(self.seed)
        self.phase = "swing"
        self.t_bal: float | None = None
        self.t_rel = 0.0
        self.a_rand = 0.0
        self.t_draw = -1.0
        self.releases = 0

    def step(self, stamp_ns: int, q: np.ndarray):
        t = stamp_ns * 1e-9
        u, tau = self.inner.step(stamp_ns, q)
        if self.phase == "swing":
            if self.inner.balancing:
                self.t_bal = t if self.t_bal is None else self.t_bal
                if t - self.t_bal >= self.balance_s:
                    self.phase, self.t_rel, self.releases = "release", t, self.releases + 1
            else:
                self.t_bal = None
            return u, tau
        if t - self.t_rel >= self.release_s:
            self.phase, self.t_bal = "swing", None
            self.inner.balancing = False
            return u, tau
        g = self.inner.gains
        if t - self.t_draw >= 0.1:
            self.a_rand, self.t_draw = float(self.rng.uniform(-1, 1)) * self.excite * g.a_max, t
        qd = self.inner.filter.state.v
        a = -RELEASE_KP * q[0] - RELEASE_KD * qd[0] + self.a_rand
        a = max(-g.a_max, min(g.a_max, a))
        h00 = float(self.model.mass_matrix(q[None])[0, 0, 0])
        tau_a = h00 * a
        motor = self.inner.motor
        return np.array([(tau_a + motor.g_v * qd[0]) / motor.g_u]), np.array([tau_a, 0.0])


def _plant(system):
    """The emulator's plant: the robot's float64 rigid-body model (:mod:`sim.rigid_body`)."""
    from sim.rigid_body import rigid_body_model

    return rigid_body_model(system)


def collect(system, preset: EnergyPreset, data_dir: Path, seed: int = 0) -> tuple[dict, dict, dict]:
    """Record ``collect_s`` seconds in chunks; returns (train arrays, test arrays, info)."""
    from hil_emulator.emulator import default_hardware, make_controller, run_episode
    from hil_emulator.mcap_io import McapLogWriter
    from hil_emulator.pipeline import mcap_to_dataset

    data_dir.mkdir(parents=True, exist_ok=True)
    model = system.analytic()
    parts, info = [], {"chunks": [], "recorded_s": 0.0, "releases": 0, "safety_stops": 0}
    k = 0
    while info["recorded_s"] < preset.collect_s - 1e-9 and k < 4 * math.ceil(
        preset.collect_s / preset.chunk_s
    ):
        dur = min(preset.chunk_s, preset.collect_s - info["recorded_s"])
        hw = default_hardware(system, seed=seed + 101 * k, noise=True)
        ctl = CollectController(
            make_controller("energy", model, hw, system.name),
            preset.balance_s,
            preset.release_s,
            seed=seed + k,
        )
        path = data_dir / f"{system.name}_{k:02d}.mcap"
        meta = {
            "run": {
                "system": system.name,
                "controller": "energy-collect",
                "model": "analytic",
                "seed": str(seed + k),
                "duration_s": str(dur),
            }
        }
        with McapLogWriter(path, metadata=meta) as writer:
            res = run_episode(
                system,
                ctl,
                hw,
                dur,
                plant_model=_plant(system),
                writer=writer,
                deadline_policy=DEADLINE_POLICY,
            )
        info["recorded_s"] += res.duration_s
        info["releases"] += ctl.releases
        info["safety_stops"] += res.stop_reason is not None
        info["chunks"].append(
            {
                "file": path.name,
                "duration_s": res.duration_s,
                "stop": res.stop_reason,
                "releases": ctl.releases,
            }
        )
        k += 1
        try:
            arrays, _ = mcap_to_dataset(path)
        except McapSchemaError as exc:  # a chunk cut short by a safety stop: too few samples to filter
            info["chunks"][-1]["skipped"] = str(exc)
            continue
        parts.append(arrays)
    if not parts:
        raise RuntimeError(f"no usable recording for {system.name}")
    keys = ("q", "qd", "qdd", "tau")
    allx = {key: np.concatenate([p[key] for p in parts]) for key in keys}
    cut = int((1.0 - TEST_FRACTION) * len(allx["q"]))  # the last part of the last recording is held out
    train = {key: v[:cut] for key, v in allx.items()}
    test = {key: v[cut:] for key, v in allx.items()}
    info["train_samples"], info["test_samples"] = len(train["q"]), len(test["q"])
    return train, test, info


# ---------------------------------------------------------------------------------------------- evaluate


def swing_up_episode(system, model, preset: EnergyPreset, seed: int) -> dict:
    """One swing-up on the emulator; returns the swing-up metrics, latency and the traces."""
    from hil_emulator.emulator import default_hardware, make_controller, run_episode

    hw = default_hardware(system, seed=1000 + seed, noise=True)
    rng = np.random.default_rng(seed)
    q0 = np.array([0.0, float(rng.normal(0.0, 0.05))])
    try:
        ctl = make_controller("energy", model, hw, system.name)
    except (EnergyNotAvailableError, HilConfigError) as exc:  # no energy / LQR failed: a result
        return {"swing_up": False, "error": f"{type(exc).__name__}: {exc}"}
    res = run_episode(
        system,
        ctl,
        hw,
        preset.eval_s[system.name],
        plant_model=_plant(system),
        q0=q0,
        deadline_policy=DEADLINE_POLICY,
    )
    out = res.swing_up()
    out.update(
        {
            "stop_reason": res.stop_reason,
            "latency_p50_us": res.latency["p50_us"],
            "latency_p99_us": res.latency["p99_us"],
            "deadline_misses": res.deadline_misses,
            "wall_s": res.wall_s,
            "q": res.q,
            "qd": res.qd,
        }
    )
    return out


def _summarise(episodes: list[dict]) -> dict:
    ok = [e for e in episodes if e.get("swing_up")]
    times = [e["time_to_upright_s"] for e in ok]
    lat = [e["latency_p99_us"] for e in episodes if "latency_p99_us" in e]
    return {
        "success_rate": len(ok) / len(episodes),
        "successes": len(ok),
        "seeds": len(episodes),
        "time_to_upright_s": {
            "mean": float(np.mean(times)) if times else None,
            "std": float(np.std(times)) if times else None,
        },
        "latency_p99_us": float(max(lat)) if lat else None,
        "deadline_misses": int(sum(e.get("deadline_misses", 0) for e in episodes)),
        "per_seed": [{k: v for k, v in e.items() if k not in ("q", "qd")} for e in episodes],
    }


def step_latency(system, model, n: int = 2000) -> dict:
    """Swing-up controller step latency with ``model`` (µs): the controller is built on the analytic
    model (gains, LQR) and then runs its swing-up branch -- one ``sim.protocol.terms_at`` per step (one
    kernel call for the learned models) -- on ``model``, fed a synthetic sample stream away from upright. Wall
    (perf_counter_ns, includes preemption on a shared machine) and on-CPU (thread_time_ns)."""
    from hil_emulator.emulator import default_hardware, make_controller

    ctl = make_controller("energy", system.analytic(), default_hardware(system), system.name)
    ctl.model = model
    wall, cpu = [], []
    for k in range(n):
        q = np.array([0.3 * math.sin(0.01 * k), 1.5 * math.sin(0.013 * k)])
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


def ffnn_not_applicable(system) -> dict:
    """Build an (untrained) FF-NN and try the energy controller with it; record why it cannot work."""
    from hil_emulator.emulator import default_hardware, make_controller
    from learners.registry import build_model

    ff = build_model("ffnn", 2, [0], width=16, depth=1, continuous=list(CONTINUOUS))
    try:
        make_controller("energy", ff.dynamics(0), default_hardware(system), system.name)
    except EnergyNotAvailableError as exc:
        return {"applicable": False, "reason": f"{type(exc).__name__}: {exc}"}
    return {"applicable": True, "reason": "unexpected: the energy controller accepted the FF-NN"}


def run(
    out_dir,
    quick: bool = False,
    seeds: int | None = None,
    systems=SYSTEMS,
    progress: bool = True,
    preset: EnergyPreset | None = None,
    report: Report = no_report,
) -> dict:
    """Run the experiment into ``out_dir``; returns the metrics dict (also written to metrics.json).
    ``report`` receives the progress (:mod:`experiments.progress`)."""
    import torch

    from sim import load_system

    torch.set_num_threads(1)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if preset is None:
        preset = quick_preset() if quick else full_preset()
        if seeds is not None:
            preset.seeds = seeds
            preset.model_seeds = min(preset.model_seeds, seeds)
    t_start = time.perf_counter()
    metrics: dict = {"settings": asdict(preset), "systems": {}, "timings_s": {}}
    traces: dict = {}

    def log(msg):
        if progress:
            print(f"[energy-control {time.perf_counter() - t_start:6.1f}s] {msg}", flush=True)

    steps = Steps(report, {f"{n}: {step}": cost for n in systems for step, cost in STEP_COSTS.items()})
    for name in systems:
        system = load_system(name)
        t0 = time.perf_counter()
        steps.start(f"{name}: collect")
        train, test, info = collect(system, preset, out / "data", seed=0)
        steps.finish(f"{name}: collect")
        t_collect = time.perf_counter() - t0
        log(f"{name}: collected {info['recorded_s']:.0f} s ({info['train_samples']} train samples)")
        t0 = time.perf_counter()
        steps.start(f"{name}: train")
        sysid_fit = fit_sysid(name, train)
        sysid = sysid_fit.dynamics(0)
        sub = {k: v[:: preset.train_stride] for k, v in train.items()}
        delan, hist = train_delan(
            name,
            sub,
            range(preset.model_seeds),
            preset.epochs,
            width=preset.width,
            depth=preset.depth,
            lr=preset.lr,
            batch_size=preset.batch_size,
            continuous=list(CONTINUOUS),
        )
        t_train = time.perf_counter() - t0
        delan_views = [delan.dynamics(k) for k in range(preset.model_seeds)]  # the controllers' Warp path
        log(
            f"{name}: trained sysid + DeLaN x{preset.model_seeds} ({preset.epochs} epochs) in {t_train:.0f} s"
        )
        steps.finish(f"{name}: train")
        steps.start(f"{name}: swing-ups")
        analytic = system.analytic()
        fit = {
            "analytic": {"tau_nmse_test": tau_nmse(analytic, test, PASSIVE_VAR_FLOOR)},
            "sysid": {
                "tau_nmse_test": tau_nmse(sysid, test, PASSIVE_VAR_FLOOR),
                "theta": dict(
                    zip(sysid_fit.description.param_names(), sysid_fit.theta[0].tolist(), strict=True)
                ),
            },
            "delan": {
                "tau_nmse_test_per_seed": [tau_nmse(m, test, PASSIVE_VAR_FLOOR) for m in delan_views],
                "final_train_loss_per_seed": hist["train_loss"][-1] if hist["train_loss"] else None,
                "tau_scale": float(delan.scale()),
            },
        }
        _, v_true = analytic.energy(np.array([[0.0, 0.0], [0.0, math.pi]]), np.zeros((2, 2)))
        fit["analytic"]["E_up_J"] = float(v_true[1] - v_true[0])
        for key, m in (("sysid", sysid), ("delan", delan_views[0])):
            _, v = m.energy(np.array([[0.0, 0.0], [0.0, math.pi]]), np.zeros((2, 2)))
            fit[key]["E_up_J"] = float(v[1] - v[0])
        t0 = time.perf_counter()
        results: dict = {}
        traces[name] = {}
        for mname in ("analytic", "sysid", "delan"):
            eps = []
            for s in range(preset.seeds):
                fixed = {"analytic": analytic, "sysid": sysid}
                model = fixed.get(mname) or delan_views[s % preset.model_seeds]
                eps.append(swing_up_episode(system, model, preset, s))
            results[mname] = _summarise(eps)
            traces[name][mname] = next((e for e in eps if "q" in e), None)
            log(f"{name}/{mname}: {results[mname]['successes']}/{preset.seeds} swing-ups")
        results["ffnn"] = {"success_rate": None, **ffnn_not_applicable(system)}
        t_eval = time.perf_counter() - t0
        metrics["systems"][name] = {"models": results, "data": info, "fit": fit}
        metrics["systems"][name]["step_latency"] = {
            "delan": step_latency(system, delan_views[0], preset.latency_steps),
            "analytic": step_latency(system, analytic, preset.latency_steps),
        }
        metrics["timings_s"][name] = {"collect": t_collect, "train": t_train, "evaluate": t_eval}
        steps.finish(f"{name}: swing-ups")
    lat = [metrics["systems"][n]["models"]["delan"]["latency_p99_us"] for n in metrics["systems"]]
    lat = [x for x in lat if x is not None]
    bench = [metrics["systems"][n]["step_latency"]["delan"] for n in metrics["systems"]]
    metrics["latency"] = {
        "delan_controller_step_p99_us": max(b["wall_p99_us"] for b in bench),
        "delan_controller_step_cpu_p99_us": max(b["cpu_p99_us"] for b in bench),
        "delan_in_loop_p99_us": max(lat) if lat else None,
        "deadline_us": 2000.0,
    }
    metrics["timings_s"]["total"] = time.perf_counter() - t_start
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2, default=float))
    from experiments.control_report import energy_figures, energy_report

    energy_figures(out, traces, metrics)
    write_text_atomic(out / "report.md", energy_report(metrics))
    log(f"done -> {out}")
    return metrics
