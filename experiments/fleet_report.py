"""The report of a fleet campaign (:mod:`experiments.fleet`): ``report.md`` and its PNG figures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hil_emulator.blocks import DT


def _pct(rate: dict) -> str:
    if rate["rate"] is None:
        return "–"
    lo, hi = rate["wilson95"]
    counts = f"({rate['successes']}/{rate['episodes']})"
    return f"{100 * rate['rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] {counts}"


def _figures(out: Path, summary: dict, rows: list[dict], result, eps, worst: int) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    params = summary["randomized"]
    if params:
        fig, axes = plt.subplots(1, len(params), figsize=(3.2 * len(params), 3), squeeze=False)
        for ax, name in zip(axes[0], params, strict=True):
            bins = summary["cells"][name]
            mid = [0.5 * (b["low"] + b["high"]) for b in bins]
            rate = [np.nan if b["rate"] is None else b["rate"] for b in bins]
            err = [
                [
                    r - b["wilson95"][0] if b["rate"] is not None else 0
                    for r, b in zip(rate, bins, strict=True)
                ],
                [
                    b["wilson95"][1] - r if b["rate"] is not None else 0
                    for r, b in zip(rate, bins, strict=True)
                ],
            ]
            err = np.clip(err, 0.0, None)  # the interval's rounding may put a bound a hair past the rate
            ax.errorbar(mid, rate, yerr=err, fmt="o-", capsize=3)
            ax.set_xlabel(name)
            ax.set_ylim(-0.05, 1.05)
        axes[0][0].set_ylabel("success rate (Wilson 95 %)")
        fig.tight_layout()
        fig.savefig(out / "success_vs_parameters.png", dpi=110)
        plt.close(fig)
        names.append("success_vs_parameters.png")
    t_up = [r["time_to_upright_s"] for r in rows if r.get("time_to_upright_s") is not None]
    if t_up:
        fig, ax = plt.subplots(figsize=(4.5, 3))
        ax.hist(t_up, bins=30)
        ax.set_xlabel("time to upright (s)")
        ax.set_ylabel("episodes")
        fig.tight_layout()
        fig.savefig(out / "time_to_upright.png", dpi=110)
        plt.close(fig)
        names.append("time_to_upright.png")
    bad = [r["episode"] for r in rows if not r["success"]][:worst]
    if bad:
        fig, axes = plt.subplots(len(bad), 1, figsize=(6, 1.8 * len(bad)), squeeze=False)
        for ax, e in zip(axes[:, 0], bad, strict=True):
            q, _, _ = result.trace(e)
            t = np.arange(q.shape[0]) * DT
            for j in range(q.shape[1]):
                ax.plot(t, q[:, j], lw=0.8, label=f"q{j}")
            ax.set_title(f"episode {e}: {rows[e]['stop_reason'] or 'no swing-up'}"[:90], fontsize=8)
            ax.legend(fontsize=6, loc="upper right")
        axes[-1, 0].set_xlabel("t (s)")
        fig.tight_layout()
        fig.savefig(out / "worst_episodes.png", dpi=110)
        plt.close(fig)
        names.append("worst_episodes.png")
    return names


def write_report(out: Path, summary: dict, rows: list[dict], result, eps, worst: int) -> None:
    """``report.md`` with the success table, the cells, the re-run equivalence and the figures."""
    figs = _figures(out, summary, rows, result, eps, worst)
    s = summary
    lines = [
        f"# Fleet campaign: {s['system']}, {s['controller']} controller, model {s.get('model', '?')}",
        "",
        f"{s['episodes']} episodes of {s['duration_s']} s, campaign seed {s['seed']}; fleet wall "
        f"{s['fleet_wall_s']} s ({s['episodes_per_s']} episodes/s, {s['real_time_factor']}x real time); "
        f"the same episodes one by one in the single-episode emulator: ~{s['sequential_estimate_s']} s "
        f"(timed on a sample), {s['speedup_vs_sequential']}x the fleet's wall time.",
        "",
        f"**Success: {_pct(s['success'])}** (rate, Wilson 95 % interval, successes/episodes)",
        "",
    ]
    groups = [k for k in s["cells"] if not k.startswith("fault: ") and k not in s["randomized"]]
    if s["randomized"] or groups:  # groups: the model seed of an ensemble campaign
        lines += [
            "## Success per value (a discrete parameter) or quartile of each randomised parameter",
            "",
            "| parameter | value / range | success |",
        ]
        lines += ["|---|---|---|"]
        for name in [*groups, *s["randomized"]]:
            for b in s["cells"][name]:
                span = f"{b['low']:.4g}" if b["low"] == b["high"] else f"{b['low']:.4g} – {b['high']:.4g}"
                lines.append(f"| {name} | {span} | {_pct(b)} |")
        lines.append("")
    if s["faults"]:
        lines += ["## Faults", "", "| fault | with | without |", "|---|---|---|"]
        for label in s["faults"]:
            c = s["cells"][f"fault: {label}"]
            lines.append(f"| {label} | {_pct(c['with'])} | {_pct(c['without'])} |")
        lines.append("")
    stops: dict[str, int] = {}
    for r in rows:
        if r["stop_reason"]:
            key = r["stop_reason"].split(":")[0]
            stops[key] = stops.get(key, 0) + 1
    if stops:
        lines += ["## Safety stops", "", "| reason | episodes |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in sorted(stops.items())]
        lines.append("")
    if s["reruns"]:
        lines += [
            "## Episodes re-run alone (single-episode emulator, recorded)",
            "",
            "Each is replayable with `delan hil replay --in FILE --controller C --model M`; the last "
            "column is the largest |q| difference to the fleet's trace (0: bit-identical).",
            "",
            "| episode | success | MCAP | max abs q diff |",
            "|---|---|---|---|",
        ]
        for r in s["reruns"]:
            d = r["max_abs_q_diff"]
            lines.append(
                f"| {r['episode']} | {r['success']} | {Path(r['mcap']).name} | "
                f"{'–' if not math.isfinite(d) else f'{d:.3g}'} |"
            )
        lines.append("")
    lines += [f"![{f}]({f})" for f in figs]
    (out / "report.md").write_text("\n".join(lines) + "\n")
