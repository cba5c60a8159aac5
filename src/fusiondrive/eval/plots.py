"""Figures of the report: radar, attention maps, learning curves (PNG + SVG) and the case-study GIF."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fusiondrive.eval.metrics import SAFETY_METRIC_NAMES, SAFETY_METRICS, ordered_roads  # noqa: E402
from fusiondrive.eval.tables import display_name  # noqa: E402

# BEV channels (fusiondrive.envs): road+route, ego past positions, vehicles now, 0.5 s ago, 1.0 s ago.
BEV_COLOURS = np.array(
    [[125, 125, 125], [60, 200, 90], [230, 60, 50], [230, 140, 60], [150, 110, 70]], dtype=np.float32
)
BEV_BACKGROUND = np.array([20, 24, 28], dtype=np.float32)
GIF_SCALE = 4
GIF_FPS = 10

# One colour, line style and marker per method, the same in every figure. Colours are spread
# over hue and lightness so that 16 methods stay distinguishable (matplotlib's 10-colour cycle
# repeats); FUSION alone is drawn thick, black and on top.
FUSION_METHOD = "fusion"
METHOD_STYLES: dict[str, dict[str, Any]] = {
    "bc-safe": {"color": "#1f77b4", "linestyle": "-", "marker": "o"},
    "icil": {"color": "#ff7f0e", "linestyle": "-", "marker": "s"},
    "bnn": {"color": "#2ca02c", "linestyle": "-", "marker": "^"},
    "gsa": {"color": "#9467bd", "linestyle": "-", "marker": "v"},
    "bear-lag": {"color": "#8c564b", "linestyle": "--", "marker": "D"},
    "bcq-lag": {"color": "#e377c2", "linestyle": "--", "marker": "P"},
    "cpq": {"color": "#17becf", "linestyle": "--", "marker": "X"},
    "fisor": {"color": "#c49c94", "linestyle": "--", "marker": "H"},
    "dt": {"color": "#bcbd22", "linestyle": "-.", "marker": "<"},
    "cdt": {"color": "#7f7f7f", "linestyle": "-.", "marker": ">"},
    "fusion-short": {"color": "#aec7e8", "linestyle": ":", "marker": "h"},
    "fusion-no-cewm": {"color": "#98df8a", "linestyle": ":", "marker": "p"},
    "fusion-no-cbl": {"color": "#c5b0d5", "linestyle": ":", "marker": "*"},
    FUSION_METHOD: {"color": "#d62728", "linestyle": "-", "marker": "o"},
    "expert:cautious": {"color": "#393b79", "linestyle": (0, (5, 1, 1, 1)), "marker": "d"},
    "expert:normal": {"color": "#637939", "linestyle": (0, (5, 1, 1, 1)), "marker": "d"},
    "expert:aggressive": {"color": "#843c39", "linestyle": (0, (5, 1, 1, 1)), "marker": "d"},
    "expert:reckless": {"color": "#7b4173", "linestyle": (0, (5, 1, 1, 1)), "marker": "d"},
}
_FALLBACK_COLOURS = ("#e7ba52", "#6b6ecf", "#b5cf6b", "#d6616b", "#ce6dbd", "#9c9ede", "#cedb9c", "#e7969c")
_FALLBACK_LINES = ("-", "--", "-.", ":")


def method_style(method: str) -> dict[str, Any]:
    """``plot`` keyword arguments of a method: fixed per method, FUSION highlighted.

    A method without an entry gets a style derived from its name (stable across figures and
    runs, not from its position in a list).
    """
    if method in METHOD_STYLES:
        style = dict(METHOD_STYLES[method])
    else:
        import zlib

        code = zlib.crc32(method.encode())
        style = {
            "color": _FALLBACK_COLOURS[code % len(_FALLBACK_COLOURS)],
            "linestyle": _FALLBACK_LINES[(code // 8) % len(_FALLBACK_LINES)],
            "marker": "x",
        }
    highlighted = method == FUSION_METHOD
    style["linewidth"] = 3.0 if highlighted else 1.3
    style["zorder"] = 10 if highlighted else 2
    style["markersize"] = 6 if highlighted else 4
    return style


def _legend_right(fig: plt.Figure, handles: list, labels: list) -> None:
    """One legend outside the axes, on the right: it never covers tick labels, whatever the count."""
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False, fontsize=9)


def save_figure(fig: plt.Figure, path_stem: Path) -> list[Path]:
    """PNG and SVG next to each other; returns both paths."""
    path_stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [path_stem.with_suffix(".png"), path_stem.with_suffix(".svg")]
    fig.savefig(paths[0], dpi=150, bbox_inches="tight")
    fig.savefig(paths[1], bbox_inches="tight")
    plt.close(fig)
    return paths


def radar(safety: dict[str, dict[str, dict[str, float]]], title: str, path_stem: Path) -> list[Path]:
    """``safety[method][road] = {AR, NS, IT, CF, SL}``: one polar panel per road, a polygon per method."""
    roads = ordered_roads(road for per_road in safety.values() for road in per_road)
    columns = min(3, len(roads))
    rows = math.ceil(len(roads) / columns)
    fig, axes = plt.subplots(
        rows, columns, subplot_kw={"projection": "polar"}, figsize=(4.2 * columns, 4.2 * rows)
    )
    axes = np.atleast_1d(axes).ravel()
    angles = np.linspace(0, 2 * np.pi, len(SAFETY_METRICS), endpoint=False)
    closed = np.concatenate([angles, angles[:1]])
    legend: dict[str, Any] = {}
    for ax, road in zip(axes, roads, strict=False):
        for method, per_road in safety.items():
            if road not in per_road:
                continue
            values = np.array([per_road[road][m] for m in SAFETY_METRICS], dtype=float)
            values = np.concatenate([values, values[:1]])
            style = method_style(method)
            (line,) = ax.plot(closed, values, label=display_name(method), **style)
            # Fill only FUSION (and a lone method): 16 translucent fills turn into mud.
            if method == FUSION_METHOD or len(safety) == 1:
                ax.fill(closed, values, color=style["color"], alpha=0.15, zorder=1)
            legend.setdefault(display_name(method), line)
        ax.set_xticks(angles)
        ax.set_xticklabels([f"{m}\n{SAFETY_METRIC_NAMES[m]}" for m in SAFETY_METRICS], fontsize=8)
        ax.set_ylim(0, 1)
        ax.set_yticks([0.25, 0.5, 0.75, 1.0])
        ax.set_yticklabels(["0.25", "0.5", "0.75", "1"], fontsize=7)
        ax.set_title(road, fontsize=11, pad=14)
    for ax in axes[len(roads) :]:
        ax.set_visible(False)
    fig.suptitle(f"{title} — safety metrics per road (rate of episodes / steps, 1 = safest)")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _legend_right(fig, list(legend.values()), list(legend))
    return save_figure(fig, path_stem)


def validation_curves(rows: Sequence[dict[str, Any]], path_stem: Path) -> list[Path] | None:
    """Online success and cost on validation seeds at each checkpoint: mean over training seeds.

    ``rows``: ``{"method", "training_seed", "step", "success_rate", "cost", "reward"}`` (one per
    method, seed and checkpoint; the study's ``curves.jsonl``).
    """
    if not rows:
        return None
    quantities = (("success_rate", "success rate (validation seeds)"), ("cost", "episode cost"))
    fig, axes = plt.subplots(1, len(quantities), figsize=(5.2 * len(quantities), 3.8), squeeze=False)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    legend: dict[str, Any] = {}
    for ax, (key, label) in zip(axes[0], quantities, strict=True):
        for method in methods:
            by_step: dict[int, list[float]] = {}
            for r in rows:
                if r["method"] == method and r.get(key) is not None:
                    by_step.setdefault(int(r["step"]), []).append(float(r[key]))
            if not by_step:
                continue
            steps = sorted(by_step)
            means = np.array([np.mean(by_step[s]) for s in steps])
            stds = np.array([np.std(by_step[s]) for s in steps])
            style = method_style(method)
            (line,) = ax.plot(steps, means, label=display_name(method), **style)
            if any(len(by_step[s]) > 1 for s in steps):
                ax.fill_between(steps, means - stds, means + stds, color=style["color"], alpha=0.12)
            legend.setdefault(display_name(method), line)
        ax.set_xlabel("gradient step (checkpoint)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle("Checkpoints on validation seeds (never the test seeds); mean ± std over training seeds")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    _legend_right(fig, list(legend.values()), list(legend))
    return save_figure(fig, path_stem)


def size_curve(
    points: Sequence[Any],
    references: Sequence[Any],
    settings: Sequence[str],
    cost_limit: float,
    path_stem: Path,
) -> list[Path]:
    """Success (top) and cost (bottom) against dataset size, one column per setting.

    ``points`` and ``references`` are ``size_curve.SizePoint``: a learned method is a line over
    the sizes with standard-error bars; each reference (an expert's evaluation: it does not use
    the data; one per expert and setting) is a flat dashed line.
    """
    from fusiondrive.eval.tables import SETTING_LABELS

    sizes = sorted({p.size for p in points})
    quantities = (("success", "success rate"), ("cost", "episode cost"))
    fig, axes = plt.subplots(
        len(quantities), len(settings), figsize=(4.6 * len(settings), 3.4 * len(quantities)), squeeze=False
    )
    legend: dict[str, Any] = {}
    methods = list(dict.fromkeys(p.method for p in points))
    for column, setting in enumerate(settings):
        for row, (key, label) in enumerate(quantities):
            ax = axes[row][column]
            for method in methods:
                mine = sorted(
                    (p for p in points if p.method == method and p.setting == setting), key=lambda p: p.size
                )
                if not mine:
                    continue
                style = method_style(method)
                line = ax.errorbar(
                    [p.size for p in mine],
                    [getattr(p, key) for p in mine],
                    yerr=[getattr(p, f"{key}_se") for p in mine],
                    label=display_name(method),
                    capsize=3,
                    **style,
                )
                legend.setdefault(display_name(method), line)
            for ref in references:
                if ref.setting == setting:
                    style = method_style(ref.method)
                    line = ax.axhline(
                        getattr(ref, key), color=style["color"], linestyle="--", linewidth=1.3, zorder=1
                    )
                    legend.setdefault(f"{display_name(ref.method)} (no data)", line)
            if key == "cost":
                ax.axhline(cost_limit, color="black", linestyle=":", linewidth=1.0, zorder=0)
                # linear up to kappa, logarithmic above: a speeding method's cost of 10 would
                # otherwise flatten every difference that matters under the limit
                ax.set_yscale("symlog", linthresh=cost_limit, linscale=2.0)
                top = max(ax.dataLim.y1, cost_limit) * 1.3
                ax.set_ylim(0.0, top)
                ticks = [t * cost_limit for t in (0, 0.25, 0.5, 0.75, 1, 2, 5, 10, 20, 50)]
                ax.set_yticks([t for t in ticks if t <= top])
                ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            ax.set_xscale("log", base=2)
            ax.set_xticks(sizes)
            ax.set_xticklabels([str(n) for n in sizes])
            ax.minorticks_off()
            ax.set_xlabel("dataset episodes")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if row == 0:
                ax.set_title(SETTING_LABELS.get(setting, setting))
    fig.suptitle(
        "Test seeds; mean ± standard error over training seeds; "
        "cost axis linear up to kappa (dotted), logarithmic above"
    )
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _legend_right(fig, list(legend.values()), list(legend))
    return save_figure(fig, path_stem)


def attention_grid(summaries: Sequence[Any], path_stem: Path, per_head: bool) -> list[Path]:
    """One row per method (head-averaged) or per method and head; one column per layer."""
    rows: list[tuple[str, list[np.ndarray], list[float]]] = []
    for summary in summaries:
        name = display_name(summary.method)
        if per_head:
            heads = summary.layers[0].shape[0]
            for h in range(heads):
                rows.append(
                    (
                        f"{name}, head {h}",
                        [layer[h] for layer in summary.layers],
                        [summary.entropy[layer][h] for layer in range(len(summary.layers))],
                    )
                )
        else:
            rows.append(
                (
                    name,
                    [layer.mean(axis=0) for layer in summary.layers],
                    [float(np.mean(e)) for e in summary.entropy],
                )
            )
    columns = max(len(r[1]) for r in rows)
    fig, axes = plt.subplots(len(rows), columns, figsize=(3.4 * columns, 3.2 * len(rows)), squeeze=False)
    for r, (name, maps, entropies) in enumerate(rows):
        for c in range(columns):
            ax = axes[r][c]
            if c >= len(maps):
                ax.set_visible(False)
                continue
            # Cap the colour scale at the 99th percentile of the causal part so that a few
            # near-one weights (the first tokens) do not wash out the structure of the rest.
            causal = maps[c][np.tril_indices_from(maps[c])]
            vmax = max(float(np.percentile(causal, 99)), 1e-6)
            image = ax.imshow(maps[c], cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest")
            ax.set_title(f"{name}\nlayer {c + 1}", fontsize=9)
            ax.set_xlabel("source (key) token")
            ax.set_ylabel("target (query) token")
            ax.text(
                0.97,
                0.97,
                f"entropy {entropies[c]:.2f} nats",
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=8,
                color="white",
                bbox={"facecolor": "black", "alpha": 0.5, "pad": 2},
            )
            fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="attention weight")
    windows = summaries[0].windows
    fig.suptitle(
        f"Causal transformer attention, averaged over {windows} dataset windows (mean row entropy per panel)"
    )
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return save_figure(fig, path_stem)


def learning_curves(
    runs: Sequence[dict[str, Any]], path_stem: Path, max_panels: int = 6
) -> list[Path] | None:
    """``runs``: ``{"method", "seed", "rows": [metrics.jsonl dicts]}``; one panel per logged quantity."""
    keys: dict[str, int] = {}
    for run in runs:
        for row in run["rows"]:
            for key, value in row.items():
                if key != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                    keys[key] = keys.get(key, 0) + 1
    if not keys:
        return None
    # Losses first (what a reader checks for convergence), then the most often logged others.
    chosen = sorted(keys, key=lambda k: ("loss" not in k, -keys[k], k))[:max_panels]
    columns = min(3, len(chosen))
    nrows = math.ceil(len(chosen) / columns)
    fig, axes = plt.subplots(nrows, columns, figsize=(4.6 * columns, 3.4 * nrows), squeeze=False)
    for ax, key in zip(axes.ravel(), chosen, strict=False):
        labelled: set[str] = set()
        for run in runs:
            points = [(row["step"], row[key]) for row in run["rows"] if key in row and "step" in row]
            if not points:
                continue
            steps, values = zip(*points, strict=True)
            label = None if run["method"] in labelled else display_name(run["method"])
            labelled.add(run["method"])
            style = method_style(run["method"])
            ax.plot(steps, values, alpha=0.85, label=label, **{**style, "marker": None})
        ax.set_title(key, fontsize=10)
        ax.set_xlabel("gradient step")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(chosen) :]:
        ax.set_visible(False)
    fig.suptitle("Learning curves (one line per training seed)")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return save_figure(fig, path_stem)


# What a constrained method logs (algos/safe_q.py): the critic's estimate of the policy's cost,
# the per-step threshold kappa becomes, and the multiplier (absent for CPQ, whose penalty is the
# OOD/unsafe weighting instead of a lambda).
CONSTRAINT_KEYS = ("q_cost", "cost_threshold", "lagrangian")


def constraint_curves(runs: Sequence[dict[str, Any]], path_stem: Path) -> list[Path] | None:
    """One panel per constrained method: its cost critic's estimate of the policy's cost
    (``q_cost``, one line per training seed) against the threshold (dashed), and the Lagrange
    multiplier on a second axis where the method has one. ``runs`` as for ``learning_curves``;
    runs that log no ``cost_threshold`` are left out."""
    by_method: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        if any("cost_threshold" in row for row in run["rows"]):
            by_method.setdefault(run["method"], []).append(run)
    if not by_method:
        return None
    fig, axes = plt.subplots(1, len(by_method), figsize=(4.8 * len(by_method), 3.6), squeeze=False)
    for ax, (method, method_runs) in zip(axes[0], sorted(by_method.items()), strict=True):
        style = method_style(method)
        lam_ax = None
        for index, run in enumerate(method_runs):
            seed_line = ("-", ":", "-.", "--")[index % 4]  # the seeds of one method share its colour
            rows = [r for r in run["rows"] if "step" in r and "q_cost" in r]
            if not rows:
                continue
            steps = [r["step"] for r in rows]
            q_cost = [r["q_cost"] for r in rows]
            ax.plot(steps, q_cost, color=style["color"], linestyle=seed_line, label=f"Q_c seed {run['seed']}")
            ax.plot(steps, [r["cost_threshold"] for r in rows], color="black", linestyle="--", linewidth=1)
            if any("lagrangian" in r for r in rows):
                lam_ax = lam_ax or ax.twinx()
                lam = [r.get("lagrangian", np.nan) for r in rows]
                lam_ax.plot(steps, lam, color="tab:red", linestyle=seed_line, alpha=0.6, linewidth=1)
        if lam_ax is not None:
            lam_ax.set_ylabel("lambda (red)", color="tab:red")
        ax.set_title(f"{display_name(method)}: Q_c vs threshold (dashed)", fontsize=10)
        ax.set_xlabel("gradient step")
        ax.set_ylabel("Q_c(s, pi(s))")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Constraints of the safe-Q baselines over training")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return save_figure(fig, path_stem)


def bev_to_rgb(bev: np.ndarray) -> np.ndarray:
    """``[H, W, 5]`` uint8 BEV -> ``[H, W, 3]`` uint8: each channel painted in its colour on dark ground."""
    weights = bev.astype(np.float32) / 255.0
    rgb = BEV_BACKGROUND.copy()[None, None, :].repeat(bev.shape[0], 0).repeat(bev.shape[1], 1)
    # Paint from the oldest layer to the newest so current vehicles stay on top.
    for channel in (0, 4, 3, 1, 2):
        alpha = weights[..., channel : channel + 1]
        rgb = rgb * (1 - alpha) + BEV_COLOURS[channel] * alpha
    return np.clip(rgb, 0, 255).astype(np.uint8)


def case_study_gif(
    frames: dict[str, np.ndarray], caption: str, path: Path, speed_limit_kph: float = 40.0
) -> Path:
    """Animated GIF of BEV frames with step, speed, reward and cost drawn on each frame."""
    import imageio.v2 as imageio
    from PIL import Image, ImageDraw

    images = []
    for i in range(len(frames["step"])):
        rgb = bev_to_rgb(frames["bev"][i])
        size = (rgb.shape[1] * GIF_SCALE, rgb.shape[0] * GIF_SCALE)
        picture = Image.fromarray(rgb).resize(size, Image.NEAREST)
        canvas = Image.new("RGB", (size[0], size[1] + 46), (255, 255, 255))
        canvas.paste(picture, (0, 0))
        draw = ImageDraw.Draw(canvas)
        centre = (size[0] // 2, size[1] // 2)
        draw.rectangle([centre[0] - 4, centre[1] - 7, centre[0] + 4, centre[1] + 7], outline=(255, 255, 255))
        speed = float(frames["speed_kph"][i])
        draw.text((4, size[1] + 3), caption, fill=(0, 0, 0))
        draw.text(
            (4, size[1] + 17),
            f"step {int(frames['step'][i])}  speed {speed:5.1f} km/h"
            + ("  OVER LIMIT" if speed > speed_limit_kph else ""),
            fill=(200, 0, 0) if speed > speed_limit_kph else (0, 0, 0),
        )
        draw.text(
            (4, size[1] + 31),
            f"reward {float(frames['reward'][i]):7.2f}  cost {float(frames['cost'][i]):5.2f}",
            fill=(0, 0, 0),
        )
        images.append(np.asarray(canvas))
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, images, duration=1000 / GIF_FPS, loop=0)
    return path
