"""`delan train | evaluate | rollout`: train any model on a data set, evaluate or roll out a checkpoint.

Data: ``--data PATH`` (a data set written by ``delan data generate``) or ``--dataset character|uniform``
(the pendulum2 sets built in). A set with a boolean ``test`` array is split: train on the rest,
validate/evaluate on the test samples.
"""

from __future__ import annotations

import json

import numpy as np

VECTOR_KEYS = ("q", "qd", "qdd", "tau", "m", "c", "g", "p", "pdot")


DEFAULT_UNIFORM_SAMPLES = 100_000  # --dataset uniform
RUN_MARKERS = ("model.ckpt", "train_summary.json")  # files that make a folder a training run
MAX_ROLLOUT_SUBSTEPS = 1000
DEFAULT_BEYOND = 2.0  # delan evaluate --ensemble: velocity / torque factor of the out-of-domain set
MAX_BEYOND = 100.0
BEYOND_SAMPLES = 10_000  # ... and its size
ENSEMBLE_QUANTITIES = ("tau", "qdd")


def _add_data_args(p) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", help="data set .npz (with its JSON sidecar)")
    g.add_argument("--dataset", choices=("character", "uniform"), help="built-in pendulum2 set")
    p.add_argument(
        "--samples", type=int, default=None, help=f"--dataset uniform: samples ({DEFAULT_UNIFORM_SAMPLES})"
    )
    p.add_argument(
        "--data-seed",
        type=int,
        default=None,
        help="--dataset uniform: sampling seed (0, the set `delan train --dataset uniform` trains on; "
        "another seed gives held-out samples)",
    )
    p.add_argument("--force", action="store_true", help="allow sizes above the stated limits")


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
        ("refine-history", int),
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
    tr.add_argument("--overwrite", action="store_true", help="replace the run in OUT (default: refuse)")
    tr.add_argument("--no-progress", action="store_true")
    tr.set_defaults(func=_train)

    ev = sub.add_parser("evaluate", help="nMSE of tau and its components, forward error, per seed")
    ev.add_argument("checkpoint")
    _add_data_args(ev)
    ev.add_argument("--out", help="write the metrics JSON here")
    ev.add_argument(
        "--ensemble",
        action="store_true",
        help="also the S seeds as an ensemble: spread vs error calibration in domain and beyond it",
    )
    ev.add_argument(
        "--beyond",
        type=float,
        default=DEFAULT_BEYOND,
        help=f"--ensemble: out-of-domain samples up to this factor past the uniform box ({DEFAULT_BEYOND})",
    )
    ev.add_argument("--ensemble-npz", help="--ensemble: per-state mean and std over seeds to this .npz")
    ev.set_defaults(func=_evaluate)

    ro = sub.add_parser("rollout", help="roll a checkpoint out on test trajectories; VPT per seed")
    ro.add_argument("checkpoint")
    ro.add_argument("--dataset", choices=("character", "uniform"), default="uniform")
    ro.add_argument("--substeps", type=int, default=4, help="RK4 steps per sample")
    ro.add_argument("--out", help="write q, qd, truth and VPT to this .npz")
    ro.set_defaults(func=_rollout)


def _check_data_args(args) -> None:
    """``--samples`` and ``--data-seed`` (only with ``--dataset uniform``; within their limits)."""
    from experiments import cli_checks as C

    for option, value in (("--samples", args.samples), ("--data-seed", args.data_seed)):
        if value is not None and args.dataset != "uniform":
            from sim.errors import ArgumentError

            raise ArgumentError(f"{option} applies to --dataset uniform only")
    C.check_int("--samples", args.samples, minimum=1, limit="samples", force=args.force)
    C.check_seed("--data-seed", args.data_seed)


def load_arrays(args, ds=None) -> tuple[dict, dict | None, str]:
    """(train, test or None, system name) from the CLI data arguments (``ds``: the set of ``--data``
    when the caller loaded it already)."""
    if getattr(args, "data", None):
        from sim.datasets import load_dataset

        ds = ds if ds is not None else load_dataset(args.data)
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

            n = args.samples if args.samples is not None else DEFAULT_UNIFORM_SAMPLES
            seed = args.data_seed if getattr(args, "data_seed", None) is not None else 0
            arrays = generators.uniform(sysm, n, seed=seed, qdd_limits=UNIFORM_QDD_LIMITS).arrays
    vec = {k: np.asarray(arrays[k]) for k in VECTOR_KEYS if k in arrays}
    if "test" in arrays and np.asarray(arrays["test"]).any() and not np.asarray(arrays["test"]).all():
        t = np.asarray(arrays["test"]).astype(bool)
        return {k: v[~t] for k, v in vec.items()}, {k: v[t] for k, v in vec.items()}, system
    return vec, None, system


def _check_train_args(args) -> None:
    """The size options (``--force`` past their limits) and ``--epochs >= 1``; every other value is
    checked by :class:`learners.training.TrainConfig`."""
    from experiments import cli_checks as C

    _check_data_args(args)
    C.check_int("--seeds", args.seeds, minimum=1, limit="seeds", force=args.force)
    C.check_int("--epochs", args.epochs, minimum=1, limit="epochs", force=args.force)
    C.check_int("--width", args.width, minimum=1, limit="width", force=args.force)
    C.check_int("--depth", args.depth, minimum=1, limit="depth", force=args.force)
    C.check_int("--refine-history", args.refine_history, minimum=1, limit="history", force=args.force)


def _checkpoint_bytes(trainer) -> int:
    """Estimated checkpoint size: weights and Adam's two moments, the loss history, a margin."""
    params = sum(p.numel() * p.element_size() for p in trainer.model.parameters())
    return 3 * params + 32 * trainer.cfg.epochs * trainer.model.S + (1 << 16)


def _train(args) -> int:
    from experiments import cli_checks as C
    from learners.errors import DatasetMismatchError
    from learners.training import Trainer, make_config
    from sim import load_system
    from sim.errors import ArgumentError
    from sim.outputs import write_text_atomic

    _check_train_args(args)
    C.check_system("--system", args.system)
    folder = dict(markers=RUN_MARKERS, resume=args.resume, overwrite=args.overwrite)
    out = C.check_run_folder("--out", args.out, **folder)
    ds = None
    if args.data:
        from sim.datasets import load_dataset

        ds = load_dataset(args.data)
    data_system = ds.meta["system"] if ds is not None else "pendulum2"
    sysname = args.system or data_system
    if args.system is not None:
        system = load_system(args.system)  # a known name or a loadable robot file
        n_data = ds.n_dof if ds is not None else 2
        if system.n_dof != n_data:
            raise DatasetMismatchError(
                f"--system {args.system} has {system.n_dof} DoF, the data set ({data_system}) has {n_data}"
            )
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
        refine_history=args.refine_history,
        friction=args.friction,
        actuator=args.actuator,
        actuator_penalty=args.actuator_penalty,
        activation=args.activation,
        loss=args.loss,
        dtype=args.dtype,
        seeds=list(range(args.seeds)) if args.seeds is not None else None,
    )
    if args.no_progress:
        over["progress"] = False
    if sysname == "pendulum2":
        over.setdefault("continuous", [True, True])
    cfg = make_config(sysname, args.config, **over)  # checks every hyper-parameter
    if cfg.model != "sysid" and cfg.epochs < 1 and cfg.refine_iters < 1:
        raise ArgumentError(f"epochs must be >= 1 (or refine_iters >= 1), the config gives {cfg.epochs}")
    train, test, _ = load_arrays(args, ds)
    with C.locked_run_folder("--out", out, **folder):
        trainer = Trainer(cfg, train, test, checkpoint_path=out / "model.ckpt")
        if args.resume:
            trainer.resume()
        C.require_free_space(out, 2 * _checkpoint_bytes(trainer), "--out")
        hist = trainer.run()
        summary = {
            "checkpoint": str(out / "model.ckpt"),
            "epochs": hist["epochs_done"],
            "final_train_loss_per_seed": hist["train_loss"][-1] if hist["train_loss"] else None,
            "val_loss": hist["val_loss"][-1] if hist["val_loss"] else None,
        }
        write_text_atomic(out / "train_summary.json", json.dumps(summary, indent=1))
    print(json.dumps(summary))
    return 0


def _check_compatible(ck: dict, n_dof: int, system: str, checkpoint: str) -> None:
    """A checkpoint evaluated on data of its own number of DoF (DatasetMismatchError otherwise)."""
    from learners.errors import DatasetMismatchError

    ck_n = int(ck.get("n_dof", -1))
    if ck_n != n_dof:
        ck_sys = ck.get("config", {}).get("system", "?")
        raise DatasetMismatchError(
            f"checkpoint {checkpoint} is a {ck_n}-DoF model ({ck_sys}); "
            f"the data set has {n_dof} DoF ({system})"
        )


def _evaluate(args) -> int:
    from experiments import cli_checks as C
    from learners.metrics import inverse_metrics, summarize
    from learners.training import load_trained
    from sim.errors import ArgumentError
    from sim.outputs import write_text_atomic

    _check_data_args(args)
    C.check_output_file("--out", args.out)
    C.check_not_same_file("checkpoint", args.checkpoint, "--out", args.out)
    C.check_float("--beyond", args.beyond, above=1.0, maximum=MAX_BEYOND)
    C.check_output_file("--ensemble-npz", args.ensemble_npz, suffix=".npz")
    if args.ensemble_npz and not args.ensemble:
        raise ArgumentError("--ensemble-npz needs --ensemble")
    model, ck = load_trained(args.checkpoint)
    ds = None
    if args.data:
        from sim.datasets import load_dataset

        ds = load_dataset(args.data)
    train, test, system = load_arrays(args, ds)
    _check_compatible(ck, train["q"].shape[1], system, args.checkpoint)
    arrays = test if test is not None else train
    res = inverse_metrics(model, arrays)
    res.pop("_pred")
    out = {k: summarize(v) for k, v in res.items()}
    if args.ensemble:
        out["ensemble"] = _ensemble(model, arrays, system, None if ds is None else ds.meta, args)
    text = json.dumps(out, indent=1)
    if args.out:
        write_text_atomic(args.out, text)
    print(text)
    return 0


def _ensemble(model, arrays: dict, system_name: str, meta: dict | None, args) -> dict:
    """The seeds as an ensemble (learners.ensemble): the spread-error calibration of tau (the inverse
    model) and of qdd (the forward model) on the evaluated set, on a set past the data's uniform box
    by ``--beyond`` (velocities, and accelerations or torques as the data set sampled them; ``meta``:
    the ``--data`` set's, None for the built-in sets) and on both together ("mixed": does the spread
    find the far states' errors?), the last two in the evaluated set's unit (the quantity's variance
    on it); the per-state statistics to ``--ensemble-npz``."""
    import sim
    from experiments.model_prediction import UNIFORM_QDD_LIMITS
    from learners.ensemble import calibrate_sets, ensemble_stats
    from learners.metrics import PASSIVE_VAR_FLOOR, seed_predictions
    from sim import generators
    from sim.outputs import atomic_write

    if meta is None:  # the built-in pendulum2 sets (load_arrays): no damping, qdd sampled
        system, qdd_limits = sim.load_system(system_name, damping=False), UNIFORM_QDD_LIMITS
    else:  # as `delan data generate` labels (the default system); qdd sampled if the set was
        system, qdd_limits = sim.load_system(system_name), meta.get("ranges", {}).get("qdd_abs_max")
    floor = 0.0 if all(system.actuated) else PASSIVE_VAR_FLOOR
    far = generators.uniform(system, BEYOND_SAMPLES, seed=1, qdd_limits=qdd_limits, beyond=args.beyond).arrays
    keys = ("q", "qd", "qdd", "tau")
    sets = {"in_domain": {k: arrays[k] for k in keys}, "beyond": {k: far[k] for k in keys}}
    pred = seed_predictions(model, arrays)
    res: dict = {"beyond_factor": args.beyond}
    # the inverse model's torque and the forward model's acceleration, in the evaluated set's unit
    res |= calibrate_sets(
        model, sets, {"mixed": ("in_domain", "beyond")}, ENSEMBLE_QUANTITIES, floor, {"in_domain": pred}
    )
    if args.ensemble_npz:
        stats = ensemble_stats(pred)
        with atomic_write(args.ensemble_npz) as f:
            np.savez(f, **{f"{k}_{m}": v[m] for k, v in stats.items() for m in ("mean", "std")})
    return res


def _rollout(args) -> int:
    import sim
    from experiments import cli_checks as C
    from experiments.model_prediction import _stack_traj, load_data, quick_preset, truth_rollout
    from learners.metrics import rollout, summarize, valid_prediction_time
    from learners.training import load_trained
    from sim.outputs import atomic_write

    C.check_int("--substeps", args.substeps, minimum=1, maximum=MAX_ROLLOUT_SUBSTEPS)
    C.check_output_file("--out", args.out, suffix=".npz")
    model, ck = load_trained(args.checkpoint)
    _check_compatible(ck, 2, "pendulum2 test trajectories", args.checkpoint)
    if ck["config"].get("system") != "pendulum2":
        from learners.errors import DatasetMismatchError

        raise DatasetMismatchError(
            f"rollout runs the pendulum2 test trajectories; checkpoint {args.checkpoint} is a model of "
            f"{ck['config'].get('system')}"
        )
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
        with atomic_write(args.out) as f:
            np.savez(f, q=ro["q"], qd=ro["qd"], q_true=truth["q"], qd_true=truth["qd"], vpt=vpt)
    return 0
