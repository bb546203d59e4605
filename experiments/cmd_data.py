"""`delan data generate|info`: make and inspect data sets."""

from __future__ import annotations

import json
import time

# bytes per sample per stored float: q, qd, qdd, tau, m, c, g, p, pdot (9 n) + H (n^2) + a few [N]
_FLOAT_BYTES = 8


def register(sub) -> None:
    data = sub.add_parser("data", help="generate and inspect data sets")
    dsub = data.add_subparsers(dest="data_command", required=True)

    gen = dsub.add_parser("generate", help="generate a data set (.npz + JSON sidecar)")
    gen.add_argument("system", help="pendulum2, cartpole, furuta, wam4, or a URDF/MJCF path")
    gen.add_argument("kind", help="uniform, character, release, torque-profile, uniform-test")
    gen.add_argument("--out", required=True, help="output .npz path (sidecar .json written beside it)")
    gen.add_argument(
        "--samples", type=int, default=None, help="samples (uniform, default 100000) or trajectories (3)"
    )
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--rate", type=float, default=None, help="character: re-derive at this rate (Hz)")
    gen.add_argument("--force", action="store_true", help="allow sizes above the stated limits")
    gen.set_defaults(func=_generate)

    info = dsub.add_parser("info", help="summarise a data set")
    info.add_argument("path")
    info.add_argument("--json", action="store_true", help="print the full summary as JSON")
    info.set_defaults(func=_info)


def _dataset_bytes(n_samples: int, n_dof: int) -> int:
    """Estimated bytes of a data set of ``n_samples`` (written once, plus its temporary copy)."""
    return 2 * n_samples * (9 * n_dof + n_dof * n_dof + 3) * _FLOAT_BYTES


def _generate(args) -> int:
    from experiments import cli_checks as C
    from sim import load_system
    from sim.datasets import save_dataset
    from sim.generators import check_generate_args, generate

    C.check_system("system", args.system)
    C.check_seed("--seed", args.seed)
    size = "samples" if args.kind == "uniform" else "trajectories"
    C.check_int("--samples", args.samples, minimum=1, limit=size, force=args.force)
    C.check_float("--rate", args.rate, above=0.0, limit="rate", force=args.force)
    n = check_generate_args(args.kind, args.samples, args.seed, args.rate)
    out = C.check_output_file("--out", args.out, suffix=".npz")
    C.check_output_file("--out", out.with_suffix(".json"))  # the sidecar beside it
    t0 = time.perf_counter()
    system = load_system(args.system)
    if args.kind == "uniform":
        C.require_free_space(out.parent, _dataset_bytes(n, system.n_dof), "--out")
    ds = generate(system, args.kind, samples=args.samples, seed=args.seed, rate_hz=args.rate)
    path = save_dataset(out, ds.arrays, ds.meta)
    elapsed = time.perf_counter() - t0
    print(f"wrote {path} ({ds.n_samples} samples, {ds.n_dof} DoF, {args.kind}) in {elapsed:.2f} s")
    return 0


def _info(args) -> int:
    from sim.datasets import dataset_info, load_dataset

    ds = load_dataset(args.path)
    info = dataset_info(ds)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    meta = info["meta"]
    print(f"{args.path}: {meta['n_samples']} samples, {meta['n_dof']} DoF, system {meta['system']}")
    print(f"  generator {meta['generator']}, seed {meta['seed']}, dt {meta['dt']}, split {meta['split']}")
    print(f"  sha256 {meta['sha256'][:16]}...")
    for key, entry in info["arrays"].items():
        rng = ""
        if "min" in entry:
            rng = f"  min {entry['min']}  max {entry['max']}"
        print(f"  {key:8s} {str(entry['shape']):14s} {entry['dtype']:8s}{rng}")
    return 0
