"""Training-step cost of each model: the structured models on the Warp kernels vs the torch reference.

    python -m benchmarks.training [--seeds 10] [--batch 512] [--samples 2459] [--rounds 3] [--json PATH]

One Adam epoch (``samples`` states in batches of ``batch``, S stacked seeds, the model's default
loss) and one full-batch loss + gradient (the L-BFGS refinement's unit of work), for every model of
the model-prediction table at the paper's character-set architecture (2 DoF, width 64, depth 2,
tanh). The structured models run twice, on their Warp path (the default) and on the torch
reference (``use_warp=False``); rounds are interleaved across implementations and the best round is
reported, so a noisy machine slows every row alike. One thread (``torch.set_num_threads(1)``).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import torch

MODELS = ("delan-structured", "hnn-structured", "delan-blackbox", "hnn-blackbox", "ffnn")
STRUCTURED = ("delan-structured", "hnn-structured")


def _data(seeds: int, samples: int, n: int = 2) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return {k: torch.randn(seeds, samples, n, generator=gen) for k in ("q", "qd", "qdd", "tau", "p", "pdot")}


def _runner(name: str, use_warp: bool, seeds: int, batch: int, data: dict) -> dict[str, Callable[[], None]]:
    """(epoch, full-batch) closures of one model."""
    from learners.losses import compute_loss
    from learners.registry import build_model

    options = {"use_warp": use_warp} if name in STRUCTURED else {}
    model = build_model(
        name, n_dof=2, seeds=list(range(seeds)), width=64, depth=2, activation="tanh", **options
    )
    weights = {k: torch.ones(2) for k in data}
    loss = "inverse" if name == "delan-blackbox" else "auto"  # the preset's losses
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    samples = next(iter(data.values())).shape[1]

    def step(lo: int, hi: int) -> None:
        opt.zero_grad(set_to_none=True)
        compute_loss(loss, model, {k: v[:, lo:hi] for k, v in data.items()}, weights).sum().backward()

    def epoch() -> None:
        for lo in range(0, samples, batch):
            step(lo, min(lo + batch, samples))
            opt.step()

    def full() -> None:
        step(0, samples)

    return {"epoch": epoch, "full": full}


def _best(fn: Callable[[], None], rounds: int) -> float:
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def run(seeds: int, batch: int, samples: int, rounds: int) -> dict:
    from benchmarks.environment import cpu_model

    torch.set_num_threads(1)
    data = _data(seeds, samples)
    rows = [(m, True) for m in MODELS] + [(m, False) for m in STRUCTURED]
    runners = {(m, w): _runner(m, w, seeds, batch, data) for m, w in rows}
    for r in runners.values():  # warm-up: kernel loads, workspaces, first-call costs
        r["epoch"]()
        r["full"]()
    best = {key: {"epoch": float("inf"), "full": float("inf")} for key in runners}
    for _ in range(rounds):  # interleaved rounds
        for key, r in runners.items():
            for what in ("epoch", "full"):
                best[key][what] = min(best[key][what], _best(r[what], 1))
    report = {"cpu": cpu_model(), "seeds": seeds, "batch": batch, "samples": samples, "rows": []}
    for (m, w), t in best.items():
        path = "warp" if (m in STRUCTURED and w) else ("torch reference" if m in STRUCTURED else "torch")
        report["rows"].append({"model": m, "path": path, "epoch_s": t["epoch"], "full_batch_s": t["full"]})
    for m in STRUCTURED:
        fast, ref = (
            next(r for r in report["rows"] if r["model"] == m and r["path"] == p)
            for p in ("warp", "torch reference")
        )
        fast["speedup_epoch"] = ref["epoch_s"] / fast["epoch_s"]
        fast["speedup_full_batch"] = ref["full_batch_s"] / fast["full_batch_s"]
    return report


def print_table(report: dict) -> None:
    head = f"{report['seeds']} seeds, {report['samples']} samples, batch {report['batch']}, 1 thread"
    print(f"CPU: {report['cpu']}; {head}")
    print(f"{'model':18s} {'path':16s} {'epoch (s)':>10s} {'full batch (s)':>15s} {'speed-up':>10s}")
    for r in report["rows"]:
        sp = f"{r['speedup_epoch']:.2f}x / {r['speedup_full_batch']:.2f}x" if "speedup_epoch" in r else ""
        print(f"{r['model']:18s} {r['path']:16s} {r['epoch_s']:10.3f} {r['full_batch_s']:15.3f} {sp:>10s}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--samples", type=int, default=2459, help="the character set's training samples")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    report = run(args.seeds, args.batch, args.samples, args.rounds)
    print_table(report)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    return report


if __name__ == "__main__":
    main()
