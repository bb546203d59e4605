"""Reports (markdown) and figures (PNG, matplotlib Agg) of the two control experiments."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sim.outputs import save_figure_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FIGURE_DPI = 110

PAPER_ENERGY = {
    "furuta": {
        "analytic": "swings up (sim and physical)",
        "sysid": "swings up in sim; fails on the physical system (stuck on a limit cycle)",
        "delan": "swings up (sim and physical)",
        "ffnn": "not applicable (no energy)",
    },
    "cartpole": {
        "analytic": "swings up (sim and physical)",
        "sysid": "swings up (sim and physical)",
        "delan": "swings up (sim and physical)",
        "ffnn": "not applicable (no energy)",
    },
}
PAPER_ID = (
    "Simulated WAM: DeLaN and sysid equally good at 1x; sysid extrapolates best to higher velocities; "
    "DeLaN worse than the FF-NN at 1x but extrapolates better (the FF-NN overfits the training "
    "velocity). Physical WAM (motor-side sensing, cable drives): the FF-NN, which can represent "
    "effects outside the rigid-body prior, reaches the lowest tracking error; DeLaN is comparable to sysid."
)


def _fmt(x, spec=".3g") -> str:
    if x is None:
        return "–"
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return format(x, spec)


def _yes(x) -> str:
    return "–" if x is None else ("yes" if x else "no")


# ---------------------------------------------------------------------------------------------- energy


def phase_portrait_figure(name: str, per_model: dict, metrics: dict) -> Figure:
    """Pendulum angle (mod 2 pi) vs velocity of each model's trace (``per_model[m]``: ``{"q", "qd"}``
    arrays ``[K, 2]``, or None: no trace), over the dashed orbit of the upright energy E* (the swing-up's
    target: V(pi) - V(0), with the arm at rest); panel titles give the swing-ups of ``metrics``."""
    from matplotlib.figure import Figure

    from sim import analytic_model

    analytic = analytic_model(name)
    models = [m for m in ("analytic", "sysid", "delan") if m in per_model]
    fig = Figure(figsize=(4.2 * len(models), 3.6))
    axes = fig.subplots(1, len(models), squeeze=False)
    a = np.linspace(0.0, 2 * math.pi, 721)
    q = np.stack([np.zeros_like(a), a], -1)
    _, V = analytic.energy(q, np.zeros_like(q))
    _, v0 = analytic.energy(np.zeros((1, 2)), np.zeros((1, 2)))
    e_ref = float(V.max() - v0[0])
    d = float(analytic.mass_matrix(np.zeros((1, 2)))[0, 1, 1])
    w = np.sqrt(np.maximum(2.0 * (e_ref - (V - v0[0])) / d, 0.0))
    for ax, m in zip(axes[0], models, strict=True):
        tr = per_model[m]
        if tr is not None:
            ang = np.mod(tr["q"][:, 1], 2 * math.pi)
            ax.scatter(ang, tr["qd"][:, 1], s=0.4, c=np.arange(len(ang)) * 2e-3, cmap="viridis")
        ax.plot(a, w, "k--", lw=1.0, label="E*")
        ax.plot(a, -w, "k--", lw=1.0)
        res = metrics["systems"][name]["models"][m]
        ax.set_title(f"{name} / {m}: {res['successes']}/{res['seeds']} swing-ups", fontsize=9)
        ax.set_xlabel("pendulum angle (rad, upright = pi)")
        ax.set_xlim(0, 2 * math.pi)
    axes[0][0].set_ylabel("pendulum velocity (rad/s)")
    axes[0][0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def energy_figures(out: Path, traces: dict, metrics: dict) -> list[str]:
    """``phase_portrait_<system>.png`` (:func:`phase_portrait_figure` at :data:`FIGURE_DPI`) per system
    of ``traces`` (``{system: {model: trace or None}}``); returns the file names."""
    files = []
    for name, per_model in traces.items():
        path = out / f"phase_portrait_{name}.png"
        save_figure_atomic(phase_portrait_figure(name, per_model, metrics), path, FIGURE_DPI)
        files.append(path.name)
    return files


def energy_report(metrics: dict) -> str:
    s = metrics["settings"]
    lines = [
        "# Energy control (swing-up) on the emulated Furuta pendulum and cart-pole",
        "",
        f"Preset `{s['name']}`: {s['collect_s']:.0f} s of emulator data per system (swing up, balance "
        f"{s['balance_s']:.0f} s, release {s['release_s']:.0f} s, repeat), zero-phase filter + finite "
        f"differences, DeLaN ({s['model_seeds']} seeds, {s['epochs']} epochs, width {s['width']}) and "
        f"least-squares sysid; {s['seeds']} evaluation seeds per model (encoder noise, quantisation, "
        "stiction, voltage motor, 2 ms loop). Success: pendulum within 0.2 rad of upright for the final "
        "≥ 1 s and no safety stop.",
        "",
    ]
    for name, sysm in metrics["systems"].items():
        lines += [
            f"## {name}",
            "",
            "| model | success | time to upright (s) | controller p99 (µs) | "
            "test τ nMSE | paper (qualitative) |",
            "|---|---|---|---|---|---|",
        ]
        fit = sysm["fit"]
        for m in ("analytic", "sysid", "delan", "ffnn"):
            r = sysm["models"][m]
            paper = PAPER_ENERGY[name][m]
            if m == "ffnn":
                lines.append(f"| ffnn | n/a | n/a | n/a | – | {paper} — here: {r['reason']} |")
                continue
            t = r["time_to_upright_s"]
            tt = f"{_fmt(t['mean'], '.2f')} ± {_fmt(t['std'], '.2f')}" if t["mean"] is not None else "–"
            nm = fit[m].get("tau_nmse_test")
            if nm is None:
                per = fit[m]["tau_nmse_test_per_seed"]
                nm_s = f"{np.mean(per):.3g} ± {np.std(per):.2g}"
            else:
                nm_s = _fmt(nm)
            lines.append(
                f"| {m} | {r['successes']}/{r['seeds']} | {tt} | {_fmt(r['latency_p99_us'], '.0f')} "
                f"| {nm_s} | {paper} |"
            )
        e = {m: fit[m].get("E_up_J") for m in ("analytic", "sysid", "delan")}
        d = sysm["data"]
        lines += [
            "",
            f"Energy upright − hanging (J): analytic {_fmt(e['analytic'])}, sysid {_fmt(e['sysid'])}, "
            f"DeLaN seed 0 {_fmt(e['delan'])}. Data: {d['recorded_s']:.0f} s recorded, {d['releases']} "
            f"releases, {d['safety_stops']} safety stops, {d['train_samples']} train / {d['test_samples']} "
            "test samples.",
            "",
            f"![phase portrait](phase_portrait_{name}.png)",
            "",
        ]
    lat = metrics["latency"]
    lines += [
        "## Controller latency",
        "",
        "Swing-up controller step with the DeLaN model (one float64 Warp single-state call per step: "
        "the affine inverse and the energy at one state, the learned friction and torque scale "
        "around it), 2000 steps:",
        "",
        "| system | model | wall p50 (µs) | wall p99 (µs) | CPU p50 (µs) | CPU p99 (µs) |",
        "|---|---|---|---|---|---|",
    ]
    for name, sysm in metrics["systems"].items():
        for m, x in sysm["step_latency"].items():
            lines.append(
                f"| {name} | {m} | {x['wall_p50_us']:.0f} | {x['wall_p99_us']:.0f} | "
                f"{x['cpu_p50_us']:.0f} | {x['cpu_p99_us']:.0f} |"
            )
    lines += [
        "",
        f"In the closed loop (all episodes, wall clock): DeLaN p99 = "
        f"{_fmt(lat['delan_in_loop_p99_us'], '.0f')} µs; deadline {lat['deadline_us']:.0f} µs. Wall time "
        "includes preemption by other processes on a shared machine; CPU time is the step's own cost.",
        "",
        "## Notes",
        "",
        "- The data are what a real-robot log gives: quantised, noisy positions (filtered offline) and the "
        "motor force from the recorded command; the plant has stiction and viscous friction that the "
        "rigid-body prior lacks, so both learned models carry viscous + Coulomb friction terms.",
        "- The FF-NN has no energy, so the energy controller cannot be built with it (paper: n/a).",
        "- Timings (s): " + ", ".join(f"{k}: {v:.0f}" for k, v in _flat(metrics["timings_s"])) + ".",
        "",
    ]
    return "\n".join(lines)


def _flat(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}/")
        else:
            yield f"{prefix}{k}", v


# ---------------------------------------------------------------------------------------------- ID control


def tracking_figure(metrics: dict) -> Figure:
    """Tracking MSE (mean ± std over seeds) vs velocity scale per model, one panel per variant: the
    joint-side MSE on the rigid plant, the motor-side MSE (what the controller sees) under a violation."""
    from matplotlib.figure import Figure

    variants = list(metrics["variants"])
    fig = Figure(figsize=(5.0 * len(variants), 3.8))
    axes = fig.subplots(1, len(variants), squeeze=False)
    for ax, var in zip(axes[0], variants, strict=True):
        tr = metrics["variants"][var]["tracking"]
        key = "mse_joint" if var == "none" else "mse_motor"
        for model, per_scale in tr.items():
            xs = [float(s.rstrip("x")) for s in per_scale]
            ys = [per_scale[s][key]["mean"] for s in per_scale]
            es = [per_scale[s][key]["std"] for s in per_scale]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=model)
        ax.set_yscale("log")
        ax.set_xlabel("velocity scale")
        ax.set_ylabel("tracking MSE (rad²)" + (" motor side" if var != "none" else ""))
        ax.set_title("rigid WAM" if var == "none" else f"model violation: {var}", fontsize=10)
        ax.set_xticks(xs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def id_figure(out: Path, metrics: dict) -> str:
    """``tracking_mse.png``: :func:`tracking_figure` at :data:`FIGURE_DPI`; returns the file name."""
    path = out / "tracking_mse.png"
    save_figure_atomic(tracking_figure(metrics), path, FIGURE_DPI)
    return path.name


def _supervisor_lines(tr: dict, scales: list[str], eval_s: float) -> list[str]:
    """Each supervised ensemble against the same ensemble unsupervised: joint-side MSE and time in the
    fallback per scale (empty without a supervised entry)."""
    sup = {m: per for m, per in tr.items() if "fallback_s" in next(iter(per.values()))}
    if not sup:
        return []
    tol = next(iter(next(iter(sup.values())).values())).get("tolerance_rad", float("nan"))
    lines = [
        "Uncertainty supervisor (a stack's seeds as an ensemble; hold position once the seeds' torque "
        "spread, calibrated on the 1x test split, predicts a torque error of Kp x "
        f"{tol:g} rad on some joint; the threshold is in units of the training torques' std):",
        "",
        "| | threshold | " + " | ".join(scales) + " |",
        "|---|---|" + "---|" * len(scales),
    ]
    for m, per in sup.items():
        base = m.replace("-supervised", "-ensemble")
        thr = f"{next(iter(per.values()))['threshold']:.3g}"
        if base in tr:
            mse = " | ".join(f"{tr[base][sc]['mse_joint']['mean']:.2e}" for sc in scales)
            lines.append(f"| {base} MSE, no supervisor | | {mse} |")
        mse = " | ".join(f"{per[sc]['mse_joint']['mean']:.2e}" for sc in scales)
        lines.append(f"| {m} MSE | {thr} | {mse} |")
        lines.append(
            f"| {m}: time in fallback (s of {eval_s:.0f}) | | "
            + " | ".join(f"{per[sc]['fallback_s']['mean']:.2f}" for sc in scales)
            + " |"
        )
    return [*lines, ""]


def _calibration_lines(calib: dict, seeds: int) -> list[str]:
    """The ensemble-calibration table: AUROC (Spearman) of the seeds' torque spread per set."""
    if not calib:
        return []
    sets = list(next(iter(calib.values())))
    lines = [
        f"Ensemble calibration ({seeds} seeds): AUROC of the seeds' torque spread for the top-10 % "
        "errors of their mean (Spearman in brackets); 1x is the held-out test split, 2x..4x recordings "
        "of the test reference at those velocity scales, `1x+kx` both together (all in the 1x unit):",
        "",
        "| model | " + " | ".join(sets) + " |",
        "|---|" + "---|" * len(sets),
    ]
    for model, per_set in calib.items():
        cells = [f"{_fmt(c['auroc'], '.3f')} ({_fmt(c['spearman'], '.2f')})" for c in per_set.values()]
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def id_report(metrics: dict) -> str:
    s = metrics["settings"]
    lines = [
        "# Inverse-dynamics control on the emulated Barrett WAM (4 DoF)",
        "",
        f"Preset `{s['name']}`: {s['collect_s']:.0f} s of 1x cosine tracking recorded through the emulator "
        f"(torque control, motor-side encoders, joint stiction, noise, 2 ms loop), filtered offline; "
        f"FF-NN {s['epochs']['ffnn']} / DeLaN {s['epochs']['delan']} epochs (width {s['width']}, "
        f"{s['model_seeds']} seeds); tracked on the test reference for {s['eval_s']:.0f} s per run "
        f"(first {0.5} s skipped), {s['seeds']} seeds per (model, scale). MSE in rad², mean over joints.",
        "",
        f"Paper: {PAPER_ID}",
        "",
    ]
    for var, v in metrics["variants"].items():
        tr = v["tracking"]
        scales = list(next(iter(tr.values())))
        title = "rigid-body plant (simulation)" if var == "none" else f"model violation `{var}`"
        lines += [f"## {title}", ""]
        keys = ["mse_joint"] if var == "none" else ["mse_motor", "mse_joint"]
        for key in keys:
            side = {"mse_joint": "joint side", "mse_motor": "motor side (what the controller sees)"}[key]
            lines += [
                f"Tracking MSE, {side}:",
                "",
                "| model | " + " | ".join(scales) + " | test τ nMSE (1x data) |",
                "|---|" + "---|" * (len(scales) + 1),
            ]
            for model, per_scale in tr.items():
                cells = []
                for sc in scales:
                    st = per_scale[sc][key]
                    stop = per_scale[sc]["safety_stops"]
                    cells.append(f"{st['mean']:.2e} ± {st['std']:.1e}" + (f" ({stop} stops)" if stop else ""))
                nm = v["fit_tau_nmse_test"].get(model)
                lines.append(f"| {model} | " + " | ".join(cells) + f" | {_fmt(nm['mean'] if nm else None)} |")
            lines.append("")
        lines += _supervisor_lines(tr, scales, s["eval_s"])
        lines += _calibration_lines(v.get("calibration") or {}, s["model_seeds"])
        d = v["data"]
        lines += [f"Data: {d['recorded_s']:.0f} s, {d['samples']} samples, stop: {d['stop']}.", ""]
    f = metrics.get("findings") or {}
    if f:
        lines += [
            "## Paper's qualitative finding (simulation)",
            "",
            "| check (highest scale vs 1x, joint-side MSE) | paper (sim) | here |",
            "|---|---|---|",
            "| DeLaN tracks better than the FF-NN at the highest velocity scale | yes | "
            f"**{_yes(f['delan_extrapolates_better_than_ffnn'])}** |",
            "| DeLaN tracks better than the FF-NN at the training velocity (1x) | no | "
            f"{_yes(f['delan_better_than_ffnn_at_train_velocity'])} |",
            "| sysid tracks better than DeLaN at the highest velocity scale | yes | "
            f"{_yes(f.get('sysid_extrapolates_better_than_delan'))} |",
            "",
            f"MSE growth 1x→max: DeLaN x{f['delan_growth']:.3g}, FF-NN x{f['ffnn_growth']:.3g}.",
            "",
        ]
    lines += [
        "## Notes",
        "",
        "- `analytic` is the plant's own rigid-body model (libbarrett constants) but the emulated "
        "joints have stiction it does not model; at 1x the WAM's joint torques are dominated by that "
        "friction, which is why sysid / DeLaN (both with viscous + Coulomb terms) beat it at low "
        "velocity and why its τ nMSE on the recorded data is high.",
        "- `motor_encoder`: the controller (and the recorded data) see the motor-side angle q + τ/K; the "
        "joint-side error includes the cable stretch no model can observe from those data. All models track "
        "the motor side about as well as without the violation, the joint-side error of the low-error "
        "models rises by an order of magnitude at 1x.",
        "",
    ]
    lat = metrics.get("latency")
    if lat:
        lines += [
            "## Controller-step latency (ID controller, 2000 steps)",
            "",
            "| model | wall p50 (µs) | wall p99 (µs) | CPU p50 (µs) | CPU p99 (µs) |",
            "|---|---|---|---|---|",
        ]
        for m, x in lat.items():
            if m != "deadline_us":
                lines.append(
                    f"| {m} | {x['wall_p50_us']:.0f} | {x['wall_p99_us']:.0f} | {x['cpu_p50_us']:.0f} "
                    f"| {x['cpu_p99_us']:.0f} |"
                )
        lines += [
            "",
            f"Deadline {lat['deadline_us']:.0f} µs. Wall time includes preemption by other "
            "processes on a shared machine; CPU time is the step's own cost.",
            "",
        ]
    lines += [f"Timings (s): {', '.join(f'{k}: {v:.0f}' for k, v in _flat(metrics['timings_s']))}.", ""]
    return "\n".join(lines)
