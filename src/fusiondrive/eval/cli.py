"""Commands of the evaluation subpackage: ``evaluate`` and ``report`` (``demo``: fusiondrive.pipeline)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fusiondrive.policy import DEFAULT_ENSEMBLE_ACTION
from fusiondrive.spec import EVAL_SEED_START, VALIDATION_SEED_START


def methods_option(value: str | None, hint: str) -> list[str] | None:
    """A comma-separated ``--methods a,b``: the names, or None when not given; empty is refused."""
    if value is None:
        return None
    names = [m.strip() for m in value.split(",") if m.strip()]
    if not names:
        from fusiondrive.errors import UserError

        raise UserError(f"--methods is empty; {hint}")
    return names


def register(app: typer.Typer) -> None:
    """Add this subpackage's commands to the root app."""

    @app.command("evaluate")
    def evaluate_command(
        target: Annotated[
            str,
            typer.Argument(
                help="A training run directory, a comma-separated list of them (an ensemble of those "
                "runs), or expert:<level> (needs --data)."
            ),
        ],
        setting: Annotated[
            str,
            typer.Option(
                help="policy-mismatch (the dataset's contexts) or dynamics-mismatch (1.5x traffic)."
            ),
        ] = "policy-mismatch",
        episodes: Annotated[
            int, typer.Option(help="Episodes to run; every one runs to its end and is counted.")
        ] = 60,
        start_seed: Annotated[
            int, typer.Option(help="First scenario seed; seeds start..start+N-1 must be new to the dataset.")
        ] = EVAL_SEED_START,
        roads: Annotated[
            str | None, typer.Option(help="Comma-separated roads (default: the dataset's).")
        ] = None,
        workers: Annotated[int, typer.Option(help="Simulator processes (one MetaDrive each).")] = 1,
        backend: Annotated[str, typer.Option(help="local (process pool) or ray.")] = "local",
        address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray).")] = None,
        target_return: Annotated[
            str | None,
            typer.Option(help="Return target R0 of conditioned policies; a list (100,200,300) runs a sweep."),
        ] = None,
        cost_budget: Annotated[
            str | None,
            typer.Option(
                help="Cost budget C0 (episodic); a list (0,0.5,1,2,5,10) runs a sweep into --out DIR."
            ),
        ] = None,
        data: Annotated[
            str | None, typer.Option(help="Dataset directory: contexts and seeds for an expert target.")
        ] = None,
        out: Annotated[
            Path | None, typer.Option(help="Output JSON (default: RUN/eval/<setting>_seed<S>_n<N>.json).")
        ] = None,
        allow_seed_overlap: Annotated[
            bool, typer.Option(help="Evaluate on dataset seeds anyway (recorded in the output).")
        ] = False,
        record_frames: Annotated[
            bool, typer.Option(help="Keep BEV frames of one episode per road for the report's case study.")
        ] = False,
        density_factor: Annotated[
            float | None,
            typer.Option(help="Traffic density x this (dynamics-mismatch; default 1.5; e.g. 2 = stress)."),
        ] = None,
        members: Annotated[
            str | None,
            typer.Option(help="Ensemble members that act, e.g. 0,2 (default: the calibration's, else all)."),
        ] = None,
        act: Annotated[
            list[str] | None,
            typer.Option(
                "--act",
                help="Acting setting KEY=VALUE of a trained run (repeatable), e.g. "
                "--act speed_guard_margin_kph=2; training settings are refused.",
            ),
        ] = None,
        ensemble_action: Annotated[
            str,
            typer.Option(
                help="How an ensemble of runs (TARGET = RUN_A,RUN_B,...) combines its members' "
                "actions: cautious (mean steering, lowest throttle) or mean."
            ),
        ] = DEFAULT_ENSEMBLE_ACTION,
    ) -> None:
        """Evaluate a trained run, an ensemble of runs (RUN_A,RUN_B,...) or the IDM expert online,
        on new scenario seeds."""
        from fusiondrive.algos.presets import parse_overrides
        from fusiondrive.eval.evaluate import evaluate, parse_members
        from fusiondrive.eval.sweep import parse_values, run_sweep, sweep_dir

        budgets = parse_values(cost_budget, "--cost-budget")
        returns = parse_values(target_return, "--target-return")
        common = dict(
            roads=roads,
            workers=workers,
            backend=backend,
            address=address,
            data=data,
            allow_seed_overlap=allow_seed_overlap,
            density_factor=density_factor,
            members=parse_members(members),
            acting=parse_overrides(act or [], flag="--act"),
            ensemble_action=ensemble_action,
        )
        if len(budgets) > 1 or len(returns) > 1:
            sweep_out = out if out is not None else sweep_dir(target, setting, start_seed, episodes)
            run_sweep(target, setting, episodes, start_seed, budgets, returns, sweep_out, **common)
            return
        evaluate(
            target,
            setting,
            episodes,
            start_seed,
            target_return=returns[0],
            cost_budget=budgets[0],
            out=out,
            record_frames=record_frames,
            **common,
        )

    @app.command("calibrate")
    def calibrate_command(
        run: Annotated[str, typer.Argument(help="A training run directory of a budget-conditioned method.")],
        budgets: Annotated[str, typer.Option(help="Candidate budgets C0, comma-separated.")] = "0,0.5,1",
        episodes: Annotated[int, typer.Option(help="Validation episodes per candidate.")] = 30,
        start_seed: Annotated[
            int, typer.Option(help="First validation seed (>= 2,000,000, never a test seed).")
        ] = VALIDATION_SEED_START,
        setting: Annotated[
            str, typer.Option(help="Setting the candidates are evaluated in.")
        ] = "policy-mismatch",
        workers: Annotated[int, typer.Option(help="Simulator processes.")] = 1,
    ) -> None:
        """Choose the run's default cost budget C0 on validation seeds (written to RUN/calibration.json)."""
        from fusiondrive.eval.calibrate import calibrate
        from fusiondrive.eval.sweep import parse_values

        calibrate(run, parse_values(budgets, "--budgets"), episodes, start_seed, setting, workers=workers)

    @app.command("compare")
    def compare_command(
        method: Annotated[
            str,
            typer.Option(
                help="Method A's evaluation files: comma-separated files, quoted globs or directories."
            ),
        ],
        against: Annotated[str, typer.Option(help="Method B's evaluation files, the same way.")],
        labels: Annotated[
            str | None,
            typer.Option(help="Names of A and B in the table, comma-separated (default: their methods)."),
        ] = None,
        shared_seeds: Annotated[
            bool,
            typer.Option(
                help="Pair on the scenario seeds every run of both sides has (default: runs whose "
                "seeds differ are refused); the table's scenarios column says how many."
            ),
        ] = False,
    ) -> None:
        """Paired comparison of two methods on their shared scenario seeds: success, cost and
        reward gaps with standard errors (docs/evaluation.md, "Paired comparison")."""
        from fusiondrive.errors import UserError
        from fusiondrive.eval.compare import compare, format_comparisons

        names = None
        if labels is not None:
            parts = [part.strip() for part in labels.split(",")]
            if len(parts) != 2 or not all(parts):
                raise UserError(f"--labels takes two comma-separated names (A,B), got {labels!r}")
            names = (parts[0], parts[1])
        print(format_comparisons(compare(method, against, names, shared_seeds)))

    @app.command("report")
    def report_command(
        inputs: Annotated[
            list[str],
            typer.Argument(help="Evaluation JSON files, run directories, or directories holding them."),
        ],
        out: Annotated[
            Path | None,
            typer.Option(
                help="Report directory (index.md, tables, figures); default report, or STUDY/report."
            ),
        ] = None,
        attention_windows: Annotated[
            int, typer.Option(help="Dataset windows averaged per attention map.")
        ] = 30,
        docs: Annotated[
            Path | None,
            typer.Option(
                help="With a study directory: also write this docs-ready markdown (e.g. docs/results.md)."
            ),
        ] = None,
        readme: Annotated[
            Path | None,
            typer.Option(
                help="With a study directory: also rewrite the headline table between this file's "
                "headline markers (e.g. README.md); nothing outside them changes."
            ),
        ] = None,
        size_curve: Annotated[
            bool,
            typer.Option(
                "--size-curve",
                help="The inputs are study directories on datasets of different sizes: success and "
                "cost against dataset size (figure and tables; default --out size-curve).",
            ),
        ] = False,
        methods: Annotated[
            str | None,
            typer.Option(help="With --size-curve: comma-separated methods to draw (default: all)."),
        ] = None,
    ) -> None:
        """Tables I and II, radar, attention maps, learning curves and case study from evaluations.

        Given one study directory (``fusiondrive study run``), the report is built from its results
        registry: Tables I and II (mean ± std over training seeds), the shift table, radars and
        validation-seed checkpoint curves. With ``--size-curve``, several studies (one per dataset
        size) give success and cost against dataset size.
        """
        from fusiondrive.errors import UserError
        from fusiondrive.eval.registry import build_study_report, is_study_dir

        if size_curve:
            from fusiondrive.eval.size_curve import build_size_curve

            if readme is not None:
                raise UserError("--readme takes a single study directory, not --size-curve")
            chosen = methods_option(methods, "name at least one method, e.g. --methods fusion,bc-safe")
            index = build_size_curve(
                inputs, out if out is not None else Path("size-curve"), docs=docs, methods=chosen
            )
            print(f"size curve: {index}")
            return
        if methods is not None:
            raise UserError("--methods is an option of --size-curve")
        if len(inputs) == 1 and is_study_dir(inputs[0]):
            headline = None
            if readme is not None:
                from fusiondrive.eval.headline import render_readme_headline, write_readme_headline

                headline = render_readme_headline(inputs[0], readme)  # refusals before any work
            print(f"report: {build_study_report(inputs[0], out, docs=docs)}")
            if headline is not None:
                print(f"headline: {write_readme_headline(readme, headline)}")
            return
        if docs is not None or readme is not None:
            flag = "--docs" if docs is not None else "--readme"
            raise UserError(
                f"{flag} needs a single study directory as input (fusiondrive study run --out DIR)"
            )
        from fusiondrive.eval.report import build_report

        index = build_report(
            inputs, out if out is not None else Path("report"), attention_windows=attention_windows
        )
        print(f"report: {index}")
