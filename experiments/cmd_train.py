"""`delan train | evaluate | rollout`: train any model on a data set, evaluate or roll out a checkpoint.

Data: ``--data PATH`` (a data set written by ``delan data generate``) or ``--dataset character|uniform``
(the pendulum2 sets built in). A set with a boolean ``test`` array is split: train on the rest,
validate/evaluate on the test samples.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

VECTOR_KEYS = ("q", "qd", "qdd", "tau", "m", "c", "g", "p", "pdot")


def _add_data_args(p) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", help="data set .npz (with its JSON sidecar)")
    g.add_argument("--dataset", choices=("character", "uniform"), help="built-in pendulum2 set")
    p.add_argument("--samples", type=int, default=100_000, help="--dataset uniform: samples")


def register(sub) -> None:
    tr = sub.add_parser("train", help="train a model (S seeds stacked) and write a checkpoint")
    tr.add_argument("--model", required=True, help="registry name, e.g. delan-structured")
    tr.add_argument("--system", default=None, help="system for the defaults (default: the data set's)")
    _add_data_args(tr)
    tr.add_argument("--config", help="TOML file with TrainConfig fields (top level or [train])")
    tr.add_argument("--seeds", type=int, default=None, help="number of seeds 0..N-1 trained stacked")
    for name, typ in (
        ("epochs", int),
        ("lr", float),
        ("batch-size", int),
        ("width", int),
        ("depth", int),
        ("weight-decay", float),
        ("alpha", float),
        ("eps", float),
        ("checkpoint-every", int),
        ("val-every", int),
        ("patience", int),
        ("lr-min", float),
        ("refine-iters", int),
        ("refine-samples", int),
        ("actuator-penalty", float),
    ):
        tr.add_argument(f"--{name}", type=typ, default=None)
    tr.add_argument("--activation", default=None)
    tr.add_argument("--lr-schedule", default=None, help="constant, cosine, exponential (lr -> lr-min)")
    tr.add_argument("--friction", default=None, help="learnable friction terms, e.g. viscous,coulomb")
    tr.add_argument("--actuator", default=None, help="whitebox (u = tau + f) or blackbox (G(q) u)")
    tr.add_argument("--loss", default=None, help="auto, inverse, forward, combined, hamiltonian")
    tr.add_argument("--dtype", default=None, choices=("float32", "float64"))
    tr.add_argument("--out", required=True, help="run folder (checkpoint: OUT/model.ckpt)")
    tr.add_argument("--resume", action="store_true", help="continue from OUT/model.ckpt")
    tr.add_argument("--no-progress", action="store_true")
    tr.set_defaults(func=_train)

    ev = sub.add_parser("evaluate", help="nMSE of tau and its components, forward error, per seed")
    ev.add_argument("checkpoint")
    _add_data_args(ev)
    ev.add_argument("--out", help="write the metrics JSON here")
    ev.set_defaults(func=_evaluate)

    ro = sub.add_parser("rollout", help="roll a checkpoint out on test trajectories; VPT per seed")
    ro.add_argument("checkpoint")
    ro.add_argument("--dataset", choices=("character", "uniform"), default="uniform")
    ro.add_argument("--substeps", type=int, default=4)
    ro.add_argument("--out", help="write q, qd, truth and VPT to this .npz")
    ro.set_defaults(func=_rollout)


def load_arrays(args) -> tuple[dict, dict | None, str]:
    """(train, test or None, system name) from the CLI data arguments."""
    if getattr(args, "data", None):
        from sim.datasets import load_dataset

        ds = load_dataset(args.data)
        arrays, system = ds.arrays, ds.meta.get("system", "pendulum2")
    else:
        import sim
        from sim import generators

        system = "pendulum2"
        sysm = sim.load_system(system, damping=False)
        if args.dataset == "character":
            ds = generators.character()
            lab = generators.label_samples(sysm, ds["q"], ds["qd"], qdd=ds["qdd"])
            arrays = {**lab, "test": ds["test"]}
        else:
            from experiments.model_prediction import UNIFORM_QDD_LIMITS

            arrays = generators.uniform(sysm, args.samples, seed=0, qdd_limits=UNIFORM_QDD_LIMITS).arrays
    vec = {k: np.asarray(arrays[k]) for k in VECTOR_KEYS if k in arrays}
    if "test" in arrays and np.asarray(arrays["test"]).any() and not np.asarray(arrays["test"]).all():
        t = np.asarray(arrays["test"]).astype(bool)
        return {k: v[~t] for k, v in vec.items()}, {k: v[t] for k, v in vec.items()}, system
    return vec, None, system


def _train(args) -> int:
    from learners.training import Trainer, make_config

    train, test, system = load_arrays(args)
    over = dict(
        model=args.model,
        epochs=args.epochs,
        lr=args.lr,
        batch_size=args.batch_size,
        width=args.width,
        depth=args.depth,
        weight_decay=args.weight_decay,
        alpha=args.alpha,
        eps=args.eps,
        checkpoint_every=args.checkpoint_every,
        val_every=args.val_every,
        patience=args.patience,
        lr_min=args.lr_min,
        lr_schedule=args.lr_schedule,
        refine_iters=args.refine_iters,
        refine_samples=args.refine_samples,
        friction=args.friction,
        actuator=args.actuator,
        actuator_penalty=args.actuator_penalty,
        activation=args.activation,
        loss=args.loss,
        dtype=args.dtype,
        seeds=list(range(args.seeds)) if args.seeds else None,
    )
    if args.no_progress:
        over["progress"] = False
    sysname = args.system or system
    if sysname == "pendulum2":
        over.setdefault("continuous", [True, True])
    cfg = make_config(sysname, args.config, **over)
    out = Path(args.out)
    trainer = Trainer(cfg, train, test, checkpoint_path=out / "model.ckpt")
    if args.resume:
        trainer.resume()
    hist = trainer.run()
    summary = {
        "checkpoint": str(out / "model.ckpt"),
        "epochs": hist["epochs_done"],
        "final_train_loss_per_seed": hist["train_loss"][-1] if hist["train_loss"] else None,
        "val_loss": hist["val_loss"][-1] if hist["val_loss"] else None,
    }
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    return 0


def _evaluate(args) -> int:
    from learners.metrics import inverse_metrics, summarize
    from learners.training import load_trained

    model, _ = load_trained(args.checkpoint)
    train, test, _ = load_arrays(args)
    res = inverse_metrics(model, test if test is not None else train)
    res.pop("_pred")
    out = {k: summarize(v) for k, v in res.items()}
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


def _rollout(args) -> int:
    import sim
    from experiments.model_prediction import _stack_traj, load_data, quick_preset, truth_rollout
    from learners.metrics import rollout, summarize, valid_prediction_time
    from learners.training import load_trained

    model, _ = load_trained(args.checkpoint)
    system = sim.load_system("pendulum2", damping=False)
    preset = quick_preset()
    preset.uniform_samples = preset.uniform_test_samples = 10
    d = load_data(system, preset)[args.dataset]
    d["substeps"] = args.substeps
    truth = truth_rollout(system.analytic(), d)
    q0, qd0, p0, tau = _stack_traj(d["traj"])
    ro = rollout(model, q0, qd0, tau, d["dt"], args.substeps, p0=p0)
    vpt = valid_prediction_time(ro["q"], truth["q"], d["dt"], "paper", valid=ro["valid"])
    print(json.dumps({"vpt_s": summarize(vpt.mean(1)), "per_trajectory_seed_mean": vpt.mean(0).tolist()}))
    if args.out:
        np.savez(args.out, q=ro["q"], qd=ro["qd"], q_true=truth["q"], qd_true=truth["qd"], vpt=vpt)
    return 0
