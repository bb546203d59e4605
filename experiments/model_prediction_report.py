"""report.md and PNG figures of the model-prediction experiment (see :mod:`experiments.model_prediction`)."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from learners.training import TrainConfig
from sim.outputs import save_figure_atomic, write_text_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

LABELS = {
    "delan-structured": "structured Lagrangian",
    "delan-blackbox": "black-box Lagrangian",
    "hnn-structured": "structured Hamiltonian",
    "hnn-blackbox": "black-box Hamiltonian",
    "ffnn": "feed-forward network",
    "sysid": "system identification",
}
COLUMNS = (
    ("tau_native_nmse", "τ nMSE"),
    ("tau_nmse", "τ nMSE from (q, q̇, q̈)"),
    ("inertial_nmse", "Hq̈ nMSE"),
    ("coriolis_nmse", "c nMSE"),
    ("gravity_nmse", "g nMSE"),
    ("state_error", "q̈ nMSE"),
    ("vpt_s", "VPT (s)"),
    ("vpt_botev_s", "VPT Botev (s)"),
    ("energy_drift_J", "energy drift (J)"),
    ("energy_track_J", "energy tracking RMS (J)"),
)


TAU = "tau_native_nmse"  # the torque nMSE the paper's table and checks compare


def _fmt(m: dict | None, key: str) -> str:
    if m is None or key not in m or m[key]["mean"] is None or not np.isfinite(m[key]["mean"]):
        return "–"
    mean, std = m[key]["mean"], m[key]["std"]
    if key.startswith("vpt"):
        return f"{mean:.2f} ± {std:.2f}"
    return f"{mean:.1e} ± {std:.0e}"


def write_report(path: Path, metrics: dict, preset, timings: dict, wall: float) -> None:
    from experiments.model_prediction import PAPER

    lines = [
        f"# Model prediction on the 2-link pendulum ({preset.name} preset)",
        "",
        f"{preset.seeds} seeds trained stacked per model; wall time {wall:.0f} s. Mean ± std over seeds; "
        "paper values (10 seeds) from Lutter & Peters' table.",
        "",
        "Protocol: τ nMSE and its components on the test letters (character) or on a held-out i.i.d. "
        "uniform sample (uniform). τ nMSE is the paper's: each model's inverse in its own phase-space "
        "coordinates, (q, q̇, q̈) for the Lagrangian models and the FF-NN, the observed (q, p, ṗ) for "
        "the Hamiltonian models (τ = ṗ + ∂H/∂q; the paper compares them 'when the corresponding phase "
        "space coordinates are observed'); 'τ nMSE from (q, q̇, q̈)' gives every model the same inputs "
        "(a Hamiltonian model then solves ∂H/∂p = q̇ for p and needs its Hessian for ṗ). Black-box "
        "components via f⁻¹ at structured points; VPT = first time "
        "the squared joint-angle error exceeds 1e-2 rad² against the true model integrated with the same "
        f"RK4/ZOH protocol (character {preset.substeps_character}, "
        f"uniform {preset.substeps_uniform} substeps); "
        "Botev VPT uses normalised state error > 0.025. Uniform set: q, qd and qdd sampled uniformly "
        "(|qd| <= (6, 14) rad/s, |qdd| <= (35, 70) rad/s², covering the paper's unactuated test "
        "trajectories), tau from inverse dynamics; the paper does not publish its sampling box.",
        "",
        f"Training: Adam (lr {preset.lr:g}, {preset.lr_schedule} to {preset.lr_min:g}, batch "
        f"{preset.batch_size}, weight decay 1e-5), then full-batch stacked L-BFGS iterations (column "
        "'epochs + L-BFGS'). The paper trains with Adam alone at lr 1e-4 to convergence; the L-BFGS "
        "phase is this harness's way to reach convergence within a CPU budget."
        + "".join(
            f" {ds.capitalize()} set: L-BFGS on a fixed {n}-sample subset of its training set."
            for ds, n in preset.refine_samples.items()
            if n
        )
        + "".join(
            f" L-BFGS memory on the {ds} set: "
            + ", ".join(f"{m} pairs for {name}" for name, m in per.items())
            + f" (the others {TrainConfig.refine_history})."
            for ds, per in preset.refine_history.items()
            if per
        ),
        "",
    ]
    for ds, title in (("character", "Character data (test letters e, q, v)"), ("uniform", "Uniform data")):
        if ds not in metrics:
            continue
        lines += [f"## {title}", ""]
        head = (
            "| model | paper τ nMSE | paper VPT (s) | "
            + " | ".join(c[1] for c in COLUMNS)
            + " | epochs + L-BFGS | train s |"
        )
        lines += [head, "|" + "---|" * (head.count("|") - 1)]
        for name, m in metrics[ds].items():
            p = PAPER[ds].get(name)
            ptau, pvpt = (f"{p[0]:.1e}", p[1]) if p else ("–", "–")
            t = timings.get(ds, {}).get(name, {})
            cells = [LABELS.get(name, name) + f" (`{name}`)", ptau, pvpt] + [_fmt(m, c[0]) for c in COLUMNS]
            cells += [f"{t.get('epochs', '')} + {t.get('refine_iters', 0)}", f"{t.get('train_s', 0):.0f}"]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Paper's qualitative claims, checked on this run", ""]
    for ds in metrics:
        m = metrics[ds]

        def mean(model, key, m=m):
            return m.get(model, {}).get(key, {}).get("mean", float("nan"))

        for s in ("delan-structured", "hnn-structured"):
            if s in m and "ffnn" in m:
                ok_tau = mean(s, TAU) < mean("ffnn", TAU)
                ok_vpt = mean(s, "vpt_s") > mean("ffnn", "vpt_s")
                lines.append(
                    f"- [{ds}] {s} beats ffnn on τ nMSE: {'yes' if ok_tau else 'NO'}; on VPT: "
                    f"{'yes' if ok_vpt else 'NO'}"
                )
        for s, b in (("delan-structured", "delan-blackbox"), ("hnn-structured", "hnn-blackbox")):
            if s in m and b in m:
                ok = mean(s, TAU) < mean(b, TAU)
                lines.append(f"- [{ds}] {s} beats {b} on τ nMSE: {'yes' if ok else 'NO'}")
        for s in ("delan-structured", "hnn-structured"):
            if s in m:
                p_tau, p_vpt = PAPER[ds][s][0], float(PAPER[ds][s][1].split()[0])
                tau, vpt = mean(s, TAU), mean(s, "vpt_s")
                lines.append(
                    f"- [{ds}] {s} within 3x of the paper: τ nMSE {tau:.1e} vs {p_tau:.1e} "
                    f"({'yes' if tau <= 3 * p_tau else 'NO'}), VPT {vpt:.2f} vs {p_vpt:.2f} s "
                    f"({'yes' if vpt >= p_vpt / 3 else 'NO'})"
                )
    lines += budget_section(timings)
    figs = (["fig_inverse_character.png"] if "character" in metrics else []) + [
        f"fig_rollout_{ds}.png" for ds in metrics
    ]
    figs += [f"fig_budget_{ds}.png" for ds in metrics if _curves(timings, ds)]
    lines += ["", "Figures: " + ", ".join(f"`{f}`" for f in figs) + ".", ""]
    write_text_atomic(path, "\n".join(lines))


def _curves(timings: dict, ds: str) -> dict:
    """{model: budget curve} of the models of data set ``ds`` that recorded one."""
    return {m: t["budget_curve"] for m, t in timings.get(ds, {}).items() if t.get("budget_curve")}


def _seed_stat(fn, values: np.ndarray, axis=None) -> np.ndarray:
    """``fn`` (a nan-aware numpy reduction) over the seeds; NaN, without numpy's all-NaN warning, where
    no seed has a value (a black-box model whose every seed diverged at that step)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(values, axis=axis)


def _median_curve(points: list) -> tuple[np.ndarray, np.ndarray]:
    """(steps, median over seeds of the metric) of one phase's [[step, per-seed], ...]."""
    if not points:
        return np.zeros(0), np.zeros(0)
    med = [_seed_stat(np.nanmedian, np.asarray(p[1], dtype=float)) for p in points]
    return np.array([p[0] for p in points], dtype=float), np.array(med, dtype=float)


def budget_section(timings: dict) -> list[str]:
    """The report's plateau evidence: per model, the held-out τ nMSE (median over seeds) at the end
    of Adam and of L-BFGS, and how much it still fell over the last half of each phase's log budget
    (:func:`learners.metrics.plateau`)."""
    from learners.metrics import plateau

    lines = []
    for ds in timings:
        curves = _curves(timings, ds)
        if not curves:
            continue
        lines += [
            "",
            f"## Training budget ({ds}): held-out τ nMSE against Adam epochs and L-BFGS iterations",
            "",
            "Median over seeds of the τ nMSE column's metric (each model's native coordinates). "
            "'tail' = the value at the phase's end over its value at the start of the "
            "last half of its log budget; above 0.5 the curve has flattened (figure `fig_budget_"
            + ds
            + ".png`).",
            "",
            "| model | after Adam | Adam tail | after L-BFGS | L-BFGS tail | verdict |",
            "|---|---|---|---|---|---|",
        ]
        for name, curve in curves.items():
            cells, last_flat = [LABELS.get(name, name)], None
            for phase in ("adam", "lbfgs"):
                st, va = _median_curve(curve.get(phase, []))
                if len(va) == 0:
                    cells += ["–", "–"]
                    continue
                p = plateau(st, va)
                cells += [f"{va[-1]:.1e}", f"{p['ratio']:.2g}" if np.isfinite(p["ratio"]) else "–"]
                last_flat = p["flat"]
            verdict = (
                "flat"
                if last_flat
                else ("still falling: a larger budget helps" if last_flat is False else "–")
            )
            lines.append("| " + " | ".join([*cells, verdict]) + " |")
    return lines


def budget_figure(ds: str, curves: dict) -> Figure:
    """Held-out τ nMSE (median over seeds, band: min..max) against Adam epochs (left) and L-BFGS
    iterations (right), log-log, one line per model."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(FIGURE_WIDTH / 2, 3.6))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, phase, label in zip(axes, ("adam", "lbfgs"), ("Adam epochs", "L-BFGS iterations"), strict=True):
        for name, curve in curves.items():
            pts = curve.get(phase, [])
            if not pts:
                continue
            st, med = _median_curve(pts)
            vals = np.array([p[1] for p in pts], dtype=float)
            ax.plot(st, med, color=COLORS.get(name), marker=".", lw=1, label=name)
            lo, hi = _seed_stat(np.nanmin, vals, 1), _seed_stat(np.nanmax, vals, 1)
            ax.fill_between(st, lo, hi, color=COLORS.get(name), alpha=0.15)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel(f"held-out τ nMSE ({ds})")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


COLORS = {
    "delan-structured": "C0",
    "delan-blackbox": "C1",
    "hnn-structured": "C2",
    "hnn-blackbox": "C3",
    "ffnn": "C4",
    "sysid": "C5",
}
FIGURE_WIDTH = 16.0  # inches: four panels a row
INVERSE_FIGSIZE = (FIGURE_WIDTH, 6.0)  # inches: 2 joints x 4 torque components
INVERSE_DPI = 90
ROLLOUT_PANEL_HEIGHT = 3.0  # inches per row (one joint of one trajectory)
ROLLOUT_DPI = 80
ROLLOUT_TRAJECTORIES = 2  # trajectories shown per data set


def inverse_figure(test: dict, predictions: dict) -> Figure:
    """The character test set's torque and its components (truth, black) and each model's prediction
    (mean over seeds) per joint. ``predictions``: ``{model: {"inverse": {"tau", "m", "c", "g"}}}`` with
    ``[S, N, n]`` arrays (a ``"truth"`` entry is skipped)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=INVERSE_FIGSIZE)
    axes = fig.subplots(2, 4, sharex=True)
    for j in range(2):
        for c, (key, title) in enumerate((("tau", "τ"), ("m", "H q̈"), ("c", "c(q, q̇)"), ("g", "g(q)"))):
            ax = axes[j, c]
            ax.plot(test[key][:, j], "k", lw=2, label="truth")
            for name, pr in predictions.items():
                if name == "truth":
                    continue
                y = np.nanmean(pr["inverse"][key][..., j], axis=0)
                ax.plot(y, color=COLORS.get(name), lw=1, label=name)
            ax.set_title(f"{title}, joint {j + 1}")
    axes[0, 0].legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("test sample (letters e, q, v)")
    fig.tight_layout()
    return fig


def rollout_figure(ds: str, d: dict, raw: dict) -> Figure:
    """Rollouts of the first :data:`ROLLOUT_TRAJECTORIES` test trajectories of data set ``ds``: q, qd,
    p per joint and the energy, truth (black) and each model's median over seeds. ``d``: the data set
    (``dt``, ``traj`` labels); ``raw``: ``{"truth": {...}, model: {"rollout": {...}}}``."""
    from matplotlib.figure import Figure

    truth = raw["truth"]
    B, T1 = truth["q"].shape[:2]
    t = np.arange(T1) * d["dt"]
    nb = min(B, ROLLOUT_TRAJECTORIES)
    fig = Figure(figsize=(FIGURE_WIDTH, ROLLOUT_PANEL_HEIGHT * nb * 2))
    axes = fig.subplots(nb * 2, 4, sharex=True, squeeze=False)
    for b in range(nb):
        for j in range(2):
            row = axes[2 * b + j]
            for c, key in enumerate(("q", "qd", "p", "energy")):
                ax = row[c]
                if key == "energy" and j == 1:
                    ax.axis("off")
                    continue
                yt = truth[key][b] if key == "energy" else truth[key][b, :, j]
                ax.plot(t, yt, "k", lw=2, label="truth")
                for name, pr in raw.items():
                    if name == "truth":
                        continue
                    ro = pr["rollout"]
                    if key == "p" and "p" not in ro:
                        continue
                    y = ro[key][:, b] if key == "energy" else ro[key][:, b, :, j]
                    with np.errstate(all="ignore"), warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)  # all seeds diverged: NaN
                        ym = np.nanmedian(y, axis=0)
                    ax.plot(t, ym, color=COLORS.get(name), lw=1, label=name)
                lim = np.nanmax(np.abs(yt)) * 2 + 1e-3
                ax.set_ylim(-lim if key != "energy" else np.nanmin(yt) - lim / 2, lim)
                ax.set_title(
                    f"{ds} {d['traj'][b]['label']}: {key}" + ("" if key == "energy" else f"[{j + 1}]")
                )
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_figures(out: Path, data: dict, raw: dict, timings: dict | None = None) -> None:
    """``fig_inverse_character.png`` (:func:`inverse_figure`, when the character set ran),
    ``fig_rollout_<data set>.png`` (:func:`rollout_figure`) and, where the models recorded budget
    curves, ``fig_budget_<data set>.png`` (:func:`budget_figure`) per data set."""
    for ds in timings or {}:
        if _curves(timings, ds):
            save_figure_atomic(
                budget_figure(ds, _curves(timings, ds)), out / f"fig_budget_{ds}.png", ROLLOUT_DPI
            )
    if "character" in raw:
        fig = inverse_figure(data["character"]["test"], raw["character"])
        save_figure_atomic(fig, out / "fig_inverse_character.png", INVERSE_DPI)
    for ds in ("uniform", "character"):
        if ds in raw:
            fig = rollout_figure(ds, data[ds], raw[ds])
            save_figure_atomic(fig, out / f"fig_rollout_{ds}.png", ROLLOUT_DPI)
