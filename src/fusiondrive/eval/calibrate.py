"""Choosing a run's default cost budget C0 on validation seeds (``fusiondrive calibrate``).

A budget-conditioned policy does not spend exactly what it is asked: the budget that keeps its
realised cost under kappa is an empirical question, and it must be answered on scenarios the
final numbers are not measured on. ``calibrate`` sweeps candidate budgets on validation seeds
(``spec.VALIDATION_SEED_START`` and up, never the test seeds below it), picks

    the candidate with the highest validation success among those whose validation mean cost
    is <= kappa (ties: the lower cost); if none is, the cheapest candidate,

and writes the choice, the rule, the seeds and every candidate's numbers to
``RUN/calibration.json``. ``load_policy`` then uses it as the default ``C0``; an explicit
``--cost-budget`` still overrides it, and every evaluation records which default it used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.sweep import run_sweep
from fusiondrive.fsio import write_json_atomic
from fusiondrive.spec import CALIBRATION_DIR, CALIBRATION_FILE, COST_LIMIT, VALIDATION_SEED_START

RULE = (
    "highest validation success among budgets whose validation mean cost <= kappa "
    "(ties: lower cost); none within kappa: the cheapest budget"
)


def choose_budget(rows: list[dict[str, Any]], cost_limit: float) -> dict[str, Any]:
    """The row ``RULE`` picks from sweep rows (``cost_budget``, ``cost``, ``success_rate``)."""
    within = [r for r in rows if r["cost"] <= cost_limit]
    if within:
        return max(within, key=lambda r: (r["success_rate"], -r["cost"], -r["cost_budget"]))
    return min(rows, key=lambda r: (r["cost"], r["cost_budget"]))


def calibrate(
    run_dir: str | Path,
    budgets: list[float],
    episodes: int,
    start_seed: int = VALIDATION_SEED_START,
    setting: str = "policy-mismatch",
    cost_limit: float = COST_LIMIT,
    **evaluate_kwargs: Any,
) -> dict[str, Any]:
    run_dir = Path(run_dir)
    if start_seed < VALIDATION_SEED_START:
        raise UserError(
            f"--start-seed {start_seed} is in the test range; calibration uses validation seeds "
            f">= {VALIDATION_SEED_START} so that no test scenario chooses anything"
        )
    if len(budgets) < 2 or any(b is None or b < 0 for b in budgets):
        raise UserError("--budgets needs at least two non-negative values, e.g. 0,0.5,1")
    if not run_dir.is_dir():
        raise UserError(f"run directory {run_dir} does not exist; train it with `fusiondrive train`")
    # An existing calibration must not set the sweep's default; each point names its budget anyway.
    summary = run_sweep(
        str(run_dir),
        setting,
        episodes,
        start_seed,
        budgets,
        [None],
        run_dir / CALIBRATION_DIR,
        **evaluate_kwargs,
    )
    chosen = choose_budget(summary["rows"], cost_limit)
    result = {
        "cost_budget": chosen["cost_budget"],
        "rule": RULE,
        "cost_limit": cost_limit,
        "setting": setting,
        "episodes": episodes,
        "seeds": [start_seed, start_seed + episodes - 1],
        "candidates": summary["rows"],
        "command": (
            f"fusiondrive calibrate {run_dir} --budgets {','.join(f'{b:g}' for b in budgets)} "
            f"--episodes {episodes} --start-seed {start_seed} --setting {setting}"
        ),
    }
    write_json_atomic(run_dir / CALIBRATION_FILE, result)
    print(
        f"calibrated {run_dir}: default C0 = {chosen['cost_budget']:g} (validation cost "
        f"{chosen['cost']:.2f}, success {chosen['success_rate']:.2f} on seeds "
        f"{start_seed}..{start_seed + episodes - 1}); written to {run_dir / CALIBRATION_FILE}"
    )
    return result
