"""The paper's model-prediction experiment on the 2-link pendulum (Sec. 5.2, Table "results").

``run(out_dir, quick=...)`` trains all models (``delan-structured``, ``delan-blackbox``,
``hnn-structured``, ``hnn-blackbox``, ``ffnn`` and the ``sysid`` baseline) with S seeds stacked on

- the character set (shipped 25 Hz data; train on 17 letters, test on e, q, v), and
- the uniform set (i.i.d. samples over q in [-pi, pi], |qd| <= (6, 14) rad/s, |qdd| <= (35, 70)
  rad/s^2 with tau from inverse dynamics, generated with :func:`sim.generators.uniform`; inverse
  metrics on a held-out uniform sample, rollouts on the paper's three unactuated test trajectories),

then writes ``metrics.json`` (``{"character": {MODEL: {METRIC: {"mean", "std", "per_seed"}}},
"uniform": {...}}``), ``run.json`` (settings, timings), ``report.md`` (the table beside the paper's
numbers) and PNG figures.

Protocol details (deviations from the paper are stated in the report):
- Targets: ``p = H qd`` and ``pdot = H qdd + Hdot qd`` are recomputed from the ground truth for every
  set (the shipped ``pdot`` is a finite difference that disagrees by up to 0.015), and so are tau and its
  components (identical to the shipped values up to the rounding of the README constants).
- Uniform sampling box: the paper does not publish it. The velocity box covers its three unactuated
  test trajectories (|qd| up to 5.3 and 13 rad/s) and the acceleration box their |qdd| (up to 32 and
  68 rad/s^2). Sampling qdd (tau by inverse dynamics) rather than tau in the actuator box gives tau
  the spread of the dynamics it has to explain (std 55 / 25 N m); with tau sampled in +-(5, 3) N m,
  tau is a small residual of H qdd and c (up to 170 N m each) and its nMSE measures little else.
- Rollouts: torque held per sample (ZOH), RK4 with ``substeps`` per sample; the reference trajectory is
  the true model integrated with the same integrator, so the valid prediction time measures model error,
  not integrator or finite-difference error.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from learners.metrics import energy_drift, inverse_metrics, rollout, summarize, valid_prediction_time
from learners.training import Trainer, make_config

MODELS = ("delan-structured", "delan-blackbox", "hnn-structured", "hnn-blackbox", "ffnn", "sysid")
DATASETS = ("character", "uniform")

# Paper (Lutter & Peters), 10 seeds: tau nMSE and VPT (s) on the test sets (/work/shared/data/README.md).
PAPER = {
    "character": {
        "delan-structured": (7.7e-8, "2.32 ± 0.37"),
        "delan-blackbox": (9.9e-8, "2.76 ± 0.68"),
        "hnn-structured": (1.8e-8, "2.90 ± 0.68"),
        "hnn-blackbox": (5.5e-8, "2.19 ± 0.62"),
        "ffnn": (2.2e-6, "1.81 ± 0.49"),
    },
    "uniform": {
        "delan-structured": (2.2e-7, "5.64 ± 1.78"),
        "delan-blackbox": (2.1e-4, "3.59 ± 2.18"),
        "hnn-structured": (4.6e-7, "5.09 ± 1.91"),
        "hnn-blackbox": (3.3e-5, "3.80 ± 1.72"),
        "ffnn": (5.8e-5, "2.52 ± 0.56"),
    },
}


@dataclass
class Preset:
    """Training budget of one run. ``epochs`` / ``refine`` are ``{dataset: {model: n}}``: Adam epochs
    (the paper's optimiser, lr ``lr`` decayed to ``lr_min`` by ``lr_schedule``), then ``refine``
    full-batch stacked L-BFGS iterations (:mod:`learners.lbfgs`; 0 for none)."""

    name: str
    seeds: int = 10
    epochs: dict = field(default_factory=dict)
    refine: dict = field(default_factory=dict)
    lr: float = 1e-4
    lr_schedule: str = "constant"
    lr_min: float = 1e-6
    batch_size: int = 512
    uniform_samples: int = 100_000
    uniform_test_samples: int = 10_000
    substeps_character: int = 8  # RK4 steps per 40 ms sample
    substeps_uniform: int = 4  # RK4 steps per 20 ms sample
    dtype: str = "float32"
    # per-model loss; the black-box Lagrangian trains on the Euler-Lagrange residual alone because the
    # forward term explodes wherever its Hessian is nearly singular early in training (paper Sec. 4.4)
    losses: dict = field(default_factory=lambda: {"delan-blackbox": "inverse"})


def _per_model(value: int, **overrides: int) -> dict:
    return {m: overrides.get(m.replace("-", "_"), value) for m in MODELS if m != "sysid"} | {"sysid": 1}


def full_preset(seeds: int = 10) -> Preset:
    """The full run: Adam to a plateau, then L-BFGS to convergence on the (small) character set.

    On the 100k-sample uniform set a full-batch L-BFGS iteration costs ~10 s for 10 seeds on 2 cores,
    so the uniform set gets a longer Adam phase and no refinement. The black-box Lagrangian's Hessian
    makes its iterations ~6x dearer than the structured model's, hence its smaller budgets.
    """
    return Preset(
        "full",
        seeds,
        epochs={"character": _per_model(300, delan_blackbox=150), "uniform": _per_model(150)},
        refine={
            "character": _per_model(
                3000, hnn_structured=6000, delan_blackbox=500, hnn_blackbox=1500, ffnn=2000
            ),
            "uniform": _per_model(0),
        },
        lr=3e-3,
        lr_schedule="cosine",
        lr_min=1e-5,
    )


def quick_preset(seeds: int = 10) -> Preset:
    """Budgets sized for < 10 min on 2 free cores: a short Adam phase at a raised learning rate, then a
    short L-BFGS refinement; a 10k-sample uniform set."""
    return Preset(
        "quick",
        seeds,
        epochs={
            "character": _per_model(40, delan_blackbox=15, ffnn=150),
            "uniform": _per_model(15, delan_blackbox=2, hnn_blackbox=10, ffnn=40),
        },
        refine={
            "character": _per_model(100, delan_blackbox=20, hnn_blackbox=60),
            "uniform": _per_model(30, delan_blackbox=0, hnn_blackbox=10),
        },
        lr=1e-2,
        lr_schedule="cosine",
        lr_min=1e-3,
        uniform_samples=10_000,
        uniform_test_samples=1_000,
        substeps_character=1,
        substeps_uniform=1,
    )


# ---- data -----------------------------------------------------------------------------------------
KEYS = ("q", "qd", "qdd", "tau", "m", "c", "g", "p", "pdot")
UNIFORM_QDD_LIMITS = (35.0, 70.0)  # rad/s^2: covers the paper's unactuated uniform test trajectories


def _relabel(system, arrays: dict) -> dict:
    from sim.generators import label_samples

    lab = label_samples(system, arrays["q"], arrays["qd"], qdd=arrays["qdd"])
    return {k: lab[k] for k in KEYS}


def load_data(system, preset: Preset) -> dict:
    """{dataset: {"train", "test", "traj": [(q0, qd0, p0, tau [T, n], dt)]}}."""
    from sim.generators import character, uniform, uniform_test_trajectories

    ch = character()
    test_mask = ch.arrays["test"].astype(bool)
    arrays = _relabel(system, ch.arrays)
    out = {}
    traj = []
    tid = ch.arrays["traj_id"]
    for k in np.unique(tid[test_mask]):
        sel = np.flatnonzero(tid == k)
        traj.append(
            dict(
                q=arrays["q"][sel],
                qd=arrays["qd"][sel],
                p=arrays["p"][sel],
                tau=arrays["tau"][sel],
                label=str(ch.meta["labels"][k]),
            )
        )
    out["character"] = dict(
        train={k: v[~test_mask] for k, v in arrays.items()},
        test={k: v[test_mask] for k, v in arrays.items()},
        traj=traj,
        dt=float(ch.meta["dt"]),
        substeps=preset.substeps_character,
    )
    tr = uniform(system, preset.uniform_samples, seed=0, qdd_limits=UNIFORM_QDD_LIMITS).arrays
    te = uniform(system, preset.uniform_test_samples, seed=1, qdd_limits=UNIFORM_QDD_LIMITS).arrays
    ut = uniform_test_trajectories()
    traj = []
    for k in np.unique(ut.arrays["traj_id"]):
        sel = np.flatnonzero(ut.arrays["traj_id"] == k)
        traj.append(
            dict(
                q=ut.arrays["q"][sel],
                qd=ut.arrays["qd"][sel],
                p=ut.arrays["p"][sel],
                tau=ut.arrays["tau"][sel],
                label=f"traj{k}",
            )
        )
    out["uniform"] = dict(
        train={k: tr[k] for k in KEYS},
        test={k: te[k] for k in KEYS},
        traj=traj,
        dt=float(ut.meta["dt"]),
        substeps=preset.substeps_uniform,
    )
    return out


def _stack_traj(traj: list[dict]):
    """Common horizon (shortest trajectory): q0, qd0, p0 [B, n], tau [B, T, n]."""
    T = min(len(t["q"]) for t in traj)
    q0 = np.stack([t["q"][0] for t in traj])
    qd0 = np.stack([t["qd"][0] for t in traj])
    p0 = np.stack([t["p"][0] for t in traj])
    tau = np.stack([t["tau"][: T - 1] for t in traj])
    return q0, qd0, p0, tau


# ---- one model ------------------------------------------------------------------------------------
def evaluate_model(model, truth, data: dict, truth_roll: dict) -> tuple[dict, dict]:
    """Per-seed metrics and the raw predictions used by the figures."""
    inv = inverse_metrics(model, data["test"])
    pred = inv.pop("_pred")
    q0, qd0, p0, tau = _stack_traj(data["traj"])
    ro = rollout(model, q0, qd0, tau, data["dt"], data["substeps"], p0=p0)
    res = {k: v for k, v in inv.items()}
    vpt = valid_prediction_time(ro["q"], truth_roll["q"], data["dt"], "paper", valid=ro["valid"])
    vpt_b = valid_prediction_time(
        ro["q"], truth_roll["q"], data["dt"], "botev", ro["qd"], truth_roll["qd"], valid=ro["valid"]
    )
    res["vpt_s"] = vpt.mean(1)
    res["vpt_botev_s"] = vpt_b.mean(1)
    err = ((ro["q"] - truth_roll["q"][None]) ** 2).sum(-1)
    res["rollout_q_mse"] = np.where(np.isfinite(err), err, np.nan).mean((1, 2))
    if model.has_energy:
        res["energy_drift_J"] = energy_drift(ro["energy"]).mean(1)
    return res, {"inverse": pred, "rollout": ro}


def truth_rollout(truth, data: dict) -> dict:
    from sim.integrate import rollout_rk4

    q0, qd0, _, tau = _stack_traj(data["traj"])
    q, qd = rollout_rk4(truth, q0, qd0, tau, data["dt"], data["substeps"])
    B, T1, n = q.shape
    T, V = truth.energy(q.reshape(-1, n), qd.reshape(-1, n))
    H = truth.mass_matrix(q.reshape(-1, n))
    p = np.einsum("bij,bj->bi", H, qd.reshape(-1, n)).reshape(B, T1, n)
    return {"q": q, "qd": qd, "p": p, "energy": (T + V).reshape(B, T1)}


def run(
    out_dir: str | Path,
    quick: bool = False,
    seeds: int = 10,
    models=MODELS,
    datasets=DATASETS,
    progress: bool = True,
    preset: Preset | None = None,
    log=print,
    resume: bool = False,
) -> dict:
    """Run the experiment; returns the metrics dict (also written to ``out_dir/metrics.json``)."""
    import sim

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    preset = preset or (quick_preset(seeds) if quick else full_preset(seeds))
    t_start = time.time()
    system = sim.load_system("pendulum2", damping=False)
    truth = system.analytic()
    data = load_data(system, preset)
    log(f"data ready in {time.time() - t_start:.1f} s")
    metrics: dict = {}
    raw: dict = {}
    timings: dict = {}
    for ds in datasets:
        d = data[ds]
        troll = truth_rollout(truth, d)
        metrics[ds], raw[ds], timings[ds] = {}, {"truth": troll}, {}
        for name in models:
            t0 = time.time()
            cfg = make_config(
                "pendulum2",
                model=name,
                seeds=list(range(preset.seeds)),
                epochs=preset.epochs[ds].get(name, 100),
                refine_iters=preset.refine.get(ds, {}).get(name, 0),
                lr=preset.lr,
                lr_schedule=preset.lr_schedule,
                lr_min=preset.lr_min,
                loss=preset.losses.get(name, "auto"),
                batch_size=preset.batch_size,
                dtype=preset.dtype,
                continuous=[True, True],
                val_every=0,
                progress=progress,
            )
            ckpt = out / "checkpoints" / f"{ds}_{name}.ckpt"
            trainer = Trainer(cfg, d["train"], checkpoint_path=ckpt)
            resumed = resume and ckpt.is_file()
            if resumed:
                trainer.resume()  # continues (or skips) training; refuses another data set or config
            hist = trainer.run()
            t_train = time.time() - t0
            res, pr = evaluate_model(trainer.model, truth, d, troll)
            metrics[ds][name] = {k: summarize(v) for k, v in res.items()}
            raw[ds][name] = pr
            timings[ds][name] = {
                "train_s": t_train,
                "eval_s": time.time() - t0 - t_train,
                "epochs": hist["epochs_done"],
                "refine_iters": hist.get("refine_iters_done", 0),
                "resumed_from_checkpoint": bool(resumed),
                "final_train_loss": float(np.mean(hist["train_loss"][-1])) if hist["train_loss"] else None,
            }
            m = metrics[ds][name]
            log(
                f"[{ds}] {name}: tau nMSE {m['tau_nmse']['mean']:.2e}, VPT {m['vpt_s']['mean']:.2f} s "
                f"(train {t_train:.0f} s, eval {timings[ds][name]['eval_s']:.0f} s)"
            )
    wall = time.time() - t_start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    (out / "run.json").write_text(
        json.dumps({"preset": asdict(preset), "wall_s": wall, "timings": timings}, indent=1)
    )
    from experiments.model_prediction_report import write_figures, write_report

    write_report(out / "report.md", metrics, preset, timings, wall)
    write_figures(out, data, raw)
    log(f"done in {wall:.0f} s -> {out}")
    return metrics
