"""Budget sweeps: one trained conditioned policy evaluated at several (C0, R0) targets.

``fusiondrive evaluate RUN --cost-budget 0,0.5,1,2,5,10`` runs one full evaluation per target
(same seeds, same setting, same evaluator), writes each as an ordinary evaluation JSON, and
adds ``sweep.json``: one row per target with its mean reward, cost and success, the Spearman rank
correlation of cost (and reward) against the swept value, and the dataset's driver levels as
reference points. ``sweep_figure`` draws reward and cost against the budget from it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import TargetInfo, evaluate, load_evaluation, resolve_target
from fusiondrive.fsio import write_json_atomic
from fusiondrive.policy import DEFAULT_ENSEMBLE_ACTION

SWEEP_SCHEMA = "fusiondrive.sweep"
SWEEP_FILE = "sweep.json"


def _label(value: float | None) -> str:
    return "default" if value is None else f"{value:g}"


def parse_values(text: str | None, flag: str) -> list[float | None]:
    """``"0,0.5,1"`` -> ``[0.0, 0.5, 1.0]``; ``None`` -> ``[None]`` (the policy's default)."""
    if text is None:
        return [None]
    values: list[float | None] = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            value = float(part)
        except ValueError:
            raise UserError(
                f"{flag} expects a number or a comma-separated list of numbers, got {text!r}"
            ) from None
        if not np.isfinite(value):
            raise UserError(f"{flag} values must be finite, got {part!r}")
        values.append(value)
    if len(set(values)) != len(values):
        raise UserError(f"{flag} lists a value twice: {text!r}")
    return values


def sweep_dir(target: str, setting: str, start_seed: int, episodes: int) -> Path:
    """Default output of a sweep: beside the run's evaluations, or under evals/ for an expert."""
    name = f"sweep_{setting}_seed{start_seed}_n{episodes}"
    if Path(target).is_dir():
        return Path(target) / "eval" / name
    return Path("evals") / target.replace(":", "-") / name


def spearman(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Spearman rank correlation (average ranks for ties); None when either side is constant."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None

    def ranks(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v), dtype=np.float64)
        for value in np.unique(v):  # ties share their mean rank
            tied = v == value
            r[tied] = r[tied].mean()
        return r

    return float(np.corrcoef(ranks(x), ranks(y))[0, 1])


def _level_references(dataset_dir: str | None) -> list[dict[str, Any]]:
    """Mean episodic reward and cost of each driver level in the training data."""
    if not dataset_dir or not Path(dataset_dir).is_dir():
        return []
    from fusiondrive.data.storage import read_episode_fields

    # The episode table alone: the step data (lidar of every step) is not needed for a legend.
    table = read_episode_fields(Path(dataset_dir), ("levels", "returns", "costs"))
    levels = np.array([v.decode() if isinstance(v, bytes) else str(v) for v in table["levels"]])
    rows = []
    for level in dict.fromkeys(levels.tolist()):
        chosen = levels == level
        rows.append(
            {
                "level": level,
                "episodes": int(chosen.sum()),
                "reward": float(table["returns"][chosen].mean()),
                "cost": float(table["costs"][chosen].mean()),
            }
        )
    return rows


def _check_same_evaluation(
    path: Path, config: dict[str, Any], setting: str, start_seed: int, episodes: int, info: TargetInfo
) -> None:
    """A kept point must be this sweep's point: same scenarios and the same acting policy (weights,
    ensemble members, how the members' actions combine), else it is another evaluation's."""
    expected = {
        "setting": setting,
        "start_seed": start_seed,
        "episodes": episodes,
        "checkpoint_fingerprint": info.checkpoint_fingerprint,
        "members": info.members,
        "acting": info.acting,
    }
    if len(info.members or ()) > 1:  # one acting member combines nothing
        expected["ensemble_action"] = info.ensemble_action
    for key, value in expected.items():
        found = (config.get(key) or {}) if key == "acting" else config.get(key)  # older files lack it
        if found != value:
            raise UserError(
                f"{path} holds another evaluation ({key} {config.get(key)!r}, this sweep's {value!r}); "
                "choose a new --out for this sweep"
            )


def run_sweep(
    target: str,
    setting: str,
    episodes: int,
    start_seed: int,
    cost_budgets: Sequence[float | None],
    target_returns: Sequence[float | None],
    out_dir: str | Path,
    **evaluate_kwargs: Any,
) -> dict[str, Any]:
    """Evaluate ``target`` at every (C0, R0) pair; each result is ``out_dir/C<c>_R<r>.json``."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(
            f"--out {out_dir} is a file; a sweep writes a directory (name one that does not exist)"
        )
    pairs = [(c, r) for c in cost_budgets for r in target_returns]
    rows = []
    info: TargetInfo | None = evaluate_kwargs.get("target_info")
    for cost_budget, target_return in pairs:
        name = f"C{_label(cost_budget)}_R{_label(target_return)}.json"
        path = out_dir / name
        if path.is_file():
            result = load_evaluation(path)  # a finished point of an interrupted sweep is kept
            if info is None:
                info = resolve_target(
                    target,
                    evaluate_kwargs.get("data"),
                    evaluate_kwargs.get("members"),
                    evaluate_kwargs.get("acting"),
                    evaluate_kwargs.get("ensemble_action", DEFAULT_ENSEMBLE_ACTION),
                )
            _check_same_evaluation(path, result["config"], setting, start_seed, episodes, info)
        else:
            out_dir.mkdir(parents=True, exist_ok=True)
            result = evaluate(
                target,
                setting,
                episodes,
                start_seed,
                target_return=target_return,
                cost_budget=cost_budget,
                out=path,
                **evaluate_kwargs,
            )
        overall = result["aggregates"]["overall"]
        rows.append(
            {
                "cost_budget": cost_budget,
                "target_return": target_return,
                "file": name,
                "reward": overall["reward"]["mean"],
                "cost": overall["cost"]["mean"],
                "success_rate": overall["success_rate"]["mean"],
                "episodes": overall["episodes"],
            }
        )
    summary = {
        "schema": SWEEP_SCHEMA,
        "schema_version": 1,
        "target": target,
        "setting": setting,
        "episodes": episodes,
        "start_seed": start_seed,
        "rows": rows,
        "levels": _level_references(result["config"].get("dataset_dir")),
    }
    for swept, key in (("cost_budget", "cost"), ("target_return", "reward")):
        values = [row[swept] for row in rows]
        if len(set(values)) > 1 and None not in values:
            summary[f"spearman_{key}_vs_{swept}"] = spearman(values, [row[key] for row in rows])
    write_json_atomic(out_dir / SWEEP_FILE, summary)
    sweep_figure(summary, out_dir / "sweep.png")
    for row in rows:
        print(
            f"C0={row['cost_budget']} R0={row['target_return']}: reward {row['reward']:.1f} "
            f"cost {row['cost']:.2f} success {row['success_rate']:.2f}"
        )
    for key, value in summary.items():
        if key.startswith("spearman_"):
            print(f"{key}: {value if value is None else f'{value:.2f}'}")
    print(f"sweep: {out_dir / SWEEP_FILE}")
    return summary


def load_sweep(path: str | Path) -> dict[str, Any]:
    data = json.loads(Path(path).read_text())
    if data.get("schema") != SWEEP_SCHEMA:
        raise UserError(f"{path} is not a fusiondrive sweep file")
    return data


def sweep_figure(summary: dict[str, Any], path: str | Path) -> Path:
    """Mean reward and cost against the swept target, the data's driver levels as references."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    swept = "cost_budget" if len({r["cost_budget"] for r in rows}) > 1 else "target_return"
    rows = sorted((r for r in rows if r[swept] is not None), key=lambda r: r[swept])
    x = [r[swept] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, key, label in ((axes[0], "cost", "episodic cost"), (axes[1], "reward", "episodic reward")):
        ax.plot(
            x,
            [r[key] for r in rows],
            "o-",
            color="#d62728",
            lw=2,
            label=summary["target"].rstrip("/").split("/")[-1],
        )
        # The data's driver levels as reference points: each at its own mean episodic cost on
        # the x axis (the budget it would need), so the cost panel's diagonal reads "within budget".
        levels = summary.get("levels", []) if swept == "cost_budget" else []
        for i, level in enumerate(sorted(levels, key=lambda item: item["cost"])):
            ax.scatter(level["cost"], level[key], marker="s", s=36, color="0.45", zorder=3)
            ax.annotate(
                f"data: {level['level']}",
                (level["cost"], level[key]),
                textcoords="offset points",
                xytext=(6, -12 if i % 2 else 5),
                fontsize=7,
                color="0.3",
            )
        if key == "cost" and swept == "cost_budget":
            ax.plot(x, x, ":", color="0.5", lw=1, label="cost = budget")
        ax.set_xlabel("budget C0" if swept == "cost_budget" else "target return R0")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle(
        f"{summary['setting']}: {summary['episodes']} episodes per point, seeds from {summary['start_seed']}",
        fontsize=9,
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
