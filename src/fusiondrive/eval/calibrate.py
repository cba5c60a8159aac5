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

An ensemble run (``ensemble_size > 1``) first screens its members on the same validation seeds,
each acting alone at the lowest candidate budget (``MEMBER_RULE``): a member that breaks kappa
even when asked for the least cost (e.g. one that learned the reckless drivers' speed) would drag
the average with it. Whether dropping them helps depends on how the members combine: under the
cautious rule a speeding member no longer sets the speed, and a lone survivor loses the check the
others give it. So when screening drops any member, the screened members and all of them, each
acting together at the lowest budget, are compared by ``MEMBER_SET_RULE`` (the budget rule), and
the budget is then chosen for the winner; ``load_policy`` acts with those members.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import resolve_target
from fusiondrive.eval.sweep import run_sweep
from fusiondrive.fsio import write_json_atomic
from fusiondrive.spec import CALIBRATION_DIR, CALIBRATION_FILE, COST_LIMIT, VALIDATION_SEED_START

RULE = (
    "highest validation success among budgets whose validation mean cost <= kappa "
    "(ties: lower cost); none within kappa: the cheapest budget"
)
MEMBER_RULE = (
    "each member alone at the lowest candidate budget: keep those whose validation mean cost <= kappa; "
    "none within kappa: the cheapest member"
)
MEMBER_SET_RULE = (
    "when screening drops a member: the screened members and all members, each acting together at the "
    "lowest candidate budget; the higher validation success among those whose validation mean cost "
    "<= kappa (ties: lower cost, then the screened members); none within kappa: the cheaper set"
)


def choose_budget(rows: list[dict[str, Any]], cost_limit: float) -> dict[str, Any]:
    """The row ``RULE`` picks from sweep rows (``cost_budget``, ``cost``, ``success_rate``)."""
    within = [r for r in rows if r["cost"] <= cost_limit]
    if within:
        return max(within, key=lambda r: (r["success_rate"], -r["cost"], -r["cost_budget"]))
    return min(rows, key=lambda r: (r["cost"], r["cost_budget"]))


def choose_members(rows: list[dict[str, Any]], cost_limit: float) -> list[int]:
    """The members ``MEMBER_RULE`` keeps from rows (``member``, ``cost``)."""
    kept = [r["member"] for r in rows if r["cost"] <= cost_limit]
    return kept or [min(rows, key=lambda r: (r["cost"], r["member"]))["member"]]


def choose_member_set(rows: list[dict[str, Any]], cost_limit: float) -> dict[str, Any]:
    """The row ``MEMBER_SET_RULE`` picks from rows (``members``, ``cost``, ``success_rate``)."""
    within = [r for r in rows if r["cost"] <= cost_limit]
    if within:
        return max(within, key=lambda r: (r["success_rate"], -r["cost"], -len(r["members"])))
    return min(rows, key=lambda r: (r["cost"], len(r["members"])))


def _member_sweep_dir(run_dir: Path, members: list[int], ensemble_action: str) -> Path:
    """Named by the members and how they combine, so a calibration that acts with other members
    (or a run that combines them otherwise) never reuses these points."""
    kept = "-".join(str(m) for m in members)
    rule = f"-{ensemble_action}" if len(members) > 1 else ""
    return run_dir / CALIBRATION_DIR / f"members-{kept}{rule}"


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
    # Resolving the run also fails early, with one line, on a run that cannot be loaded.
    info = evaluate_kwargs.get("target_info") or resolve_target(str(run_dir))
    size = info.ensemble_size
    screening: dict[str, Any] = {}
    sweep_dir, members = run_dir / CALIBRATION_DIR, None
    if size > 1:

        def at_lowest_budget(acting: list[int], out_dir: Path) -> dict[str, Any]:
            """These members acting together at the lowest candidate budget: one sweep point."""
            return run_sweep(
                str(run_dir),
                setting,
                episodes,
                start_seed,
                [min(budgets)],
                [None],
                out_dir,
                members=acting,
                **evaluate_kwargs,
            )["rows"][0]

        member_rows = [
            {"member": m, **at_lowest_budget([m], run_dir / CALIBRATION_DIR / f"member{m}")}
            for m in range(size)
        ]
        screened = choose_members(member_rows, cost_limit)
        members = screened
        screening = {"member_rule": MEMBER_RULE, "member_candidates": member_rows}
        if len(screened) < size:
            set_rows = []
            for candidate in (screened, list(range(size))):
                if len(candidate) == 1:  # a lone member was just evaluated at this budget
                    point = {k: v for k, v in member_rows[candidate[0]].items() if k != "member"}
                else:
                    point = at_lowest_budget(
                        candidate, _member_sweep_dir(run_dir, candidate, info.ensemble_action)
                    )
                set_rows.append({"members": candidate, **point})
            members = choose_member_set(set_rows, cost_limit)["members"]
            screening.update(member_set_rule=MEMBER_SET_RULE, member_set_candidates=set_rows)
        screening = {"members": members, "screened_members": screened, **screening}
        sweep_dir = _member_sweep_dir(run_dir, members, info.ensemble_action)
    # Each point names its budget (and members), so an existing calibration sets nothing here.
    summary = run_sweep(
        str(run_dir),
        setting,
        episodes,
        start_seed,
        budgets,
        [None],
        sweep_dir,
        members=members,
        **evaluate_kwargs,
    )
    chosen = choose_budget(summary["rows"], cost_limit)
    result = {
        "cost_budget": chosen["cost_budget"],
        **screening,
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
    if members is not None:
        print(
            f"ensemble members acting after validation: {members} of {size} "
            f"(screening alone kept {result['screened_members']})"
        )
    print(
        f"calibrated {run_dir}: default C0 = {chosen['cost_budget']:g} (validation cost "
        f"{chosen['cost']:.2f}, success {chosen['success_rate']:.2f} on seeds "
        f"{start_seed}..{start_seed + episodes - 1}); written to {run_dir / CALIBRATION_FILE}"
    )
    return result
