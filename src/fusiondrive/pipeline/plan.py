"""The plan of a study: every job with its id, stage, dependencies, parameters and time estimate.

``make_plan`` builds the jobs stage by stage: the datasets (collected, or an existing
directory), the training runs, the calibration of C0 for the calibrated methods, the test
evaluations of every run and expert, and the validation-seed evaluations of checkpoints.
Job ids are stable: they name the job's state file and directories, so a rerun of the same
spec finds its earlier work.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.tables import ensemble_method
from fusiondrive.pipeline.spec import StudySpec, spec_error

STAGES = ("collect", "train", "calibrate", "evaluate")
# Time estimate (--dry-run) on one core of the 2-core reference machine; rough by design.
# Measured there: collecting 720 state+lidar episodes ran 325 steps/s on 2 workers; 60-episode
# evaluations ran 110-260 env steps/s per job, and an episode lasted 150-230 of 1,000 steps.
EST_COLLECT_STEPS_PER_S = {"bev": 60.0, "no_bev": 160.0}
# Updates per second of one job on one core. ("sequence", "paper"): FUSION's paper preset measured
# at 1.08 s per update (fp32, one thread; docs/research/performance.md); the transition methods'
# paper presets are not measured: their quick rate over EST_PAPER_SLOWDOWN.
EST_TRAIN_UPDATES_PER_S = {
    ("transition", "quick"): 35.0,
    ("sequence", "quick"): 12.0,
    ("sequence", "paper"): 1 / 1.08,
}
EST_PAPER_SLOWDOWN = 4.0  # unmeasured paper presets: bigger nets and batches
EST_EVAL_STEPS_PER_S = 150.0
EST_JOB_STARTUP_S = 8.0
EST_EPISODE_FRACTION = 0.2  # an episode lasts about this fraction of the horizon


@dataclass
class Job:
    id: str
    stage: str  # collect | train | calibrate | evaluate
    kind: str  # collect | dataset | train | calibrate | evaluate | curve
    deps: tuple[str, ...]
    params: dict[str, Any]
    estimate_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Job:
        return cls(
            data["id"], data["stage"], data["kind"], tuple(data["deps"]), data["params"], data["estimate_s"]
        )


# The runs a job of a later stage starts from: (method, training seed, data variant) -> job.
RunJobs = dict[tuple[str, int, str], Job]


def slug(text: str) -> str:
    return text.replace(":", "-").replace("/", "-")


def make_plan(spec: StudySpec, out: Path) -> list[Job]:
    """Every job of the study, in stage order; ids are stable (they name the job directories)."""
    datasets, main_roads = _dataset_jobs(spec, out)
    horizon = _dataset_horizon(datasets["main"])
    trains = _train_jobs(spec, out, datasets)
    calibrations = _calibrate_jobs(spec, trains, horizon)
    # What each evaluation loads: the trained run, or for a calibrated method the same run after
    # its calibration job has written RUN/calibration.json (its default C0).
    evaluated = {**trains, **calibrations}
    evaluations = _evaluate_jobs(spec, out, datasets, evaluated, main_roads, horizon)
    curves = _curve_jobs(spec, out, trains, horizon)
    return [*datasets.values(), *trains.values(), *calibrations.values(), *evaluations, *curves]


def _variants(spec: StudySpec) -> list[str]:
    """The datasets a study trains on: the main one, and one per held-out shift it evaluates."""
    return ["main"] + [v for v in ("road-shift", "style-shift") if v in spec.settings]


def _variant_of(setting: str) -> str:
    return setting if setting in ("road-shift", "style-shift") else "main"


def _dataset_jobs(spec: StudySpec, out: Path) -> tuple[dict[str, Job], list[str]]:
    """One dataset job per variant (an existing directory or a collection), and the main roads."""
    jobs: dict[str, Job] = {}
    main_roads: list[str] = []
    for variant in _variants(spec):
        if variant == "main" and "path" in spec.dataset:
            from fusiondrive.data.storage import read_manifest

            manifest = read_manifest(Path(spec.dataset["path"]))
            params = {"path": str(Path(spec.dataset["path"]))}
            job = Job(f"dataset.{variant}", "collect", "dataset", (), params)
            main_roads = list(manifest["env_config"]["roads"])
        else:
            collection = _collect_spec_dict(spec, variant)
            env = collection["env_config"]
            steps = collection["episodes"] * env["horizon"] * EST_EPISODE_FRACTION
            rate = EST_COLLECT_STEPS_PER_S["bev" if "bev" in env["modalities"] else "no_bev"] * spec.workers
            job = Job(
                f"collect.{variant}",
                "collect",
                "collect",
                (),
                {"path": str(out / "data" / variant), "collection": collection, "workers": spec.workers},
                EST_JOB_STARTUP_S + steps / rate,
            )
            if variant == "main":
                main_roads = list(env["roads"])
        jobs[variant] = job
    return jobs, main_roads


def _collect_spec_dict(spec: StudySpec, variant: str) -> dict[str, Any]:
    from fusiondrive.data.collect import build_spec

    d = spec.dataset
    episodes = d.get("episodes")
    if variant != "main" and spec.shift_episodes is not None:
        episodes = spec.shift_episodes
    kwargs: dict[str, Any] = {"episodes": episodes, "seed": d.get("seed")}
    base = build_spec(d["preset"], **kwargs)
    if variant == "road-shift":
        outside = [r for r in spec.train_roads if r not in base.env_config["roads"]]
        if outside:
            raise spec_error(spec.source, f"shift.train_roads {outside} are not roads of the dataset")
        kwargs["roads"] = list(spec.train_roads)
    elif variant == "style-shift":
        levels = [lv for lv in base.level_mixture if lv != spec.drop_level]
        if not levels:
            raise spec_error(spec.source, f"dropping {spec.drop_level!r} leaves no driver level to collect")
        kwargs["levels"] = levels
    collection = build_spec(d["preset"], **kwargs)
    return dataclasses.asdict(collection)


def _dataset_horizon(job: Job) -> int:
    if job.kind == "collect":
        return int(job.params["collection"]["env_config"]["horizon"])
    from fusiondrive.data.storage import read_manifest

    return int(read_manifest(Path(job.params["path"]))["env_config"].get("horizon", 1000))


def _held_out_roads(spec: StudySpec, main_roads: list[str]) -> list[str]:
    held = [r for r in main_roads if r not in spec.train_roads]
    if not held:
        raise spec_error(
            spec.source, "shift.train_roads covers every road of the dataset; leave at least one out"
        )
    return held


def _train_jobs(spec: StudySpec, out: Path, datasets: dict[str, Job]) -> RunJobs:
    """A run per (method, seed) on each dataset variant that some setting or curve needs."""
    main_needed = any(s in spec.settings for s in ("policy-mismatch", "dynamics-mismatch", "stress"))
    trains: RunJobs = {}
    for method in spec.methods:
        for seed in spec.seeds:
            for variant in datasets:
                curve = method in spec.curve_methods and seed in spec.curve_seeds
                if variant != "main" or main_needed or curve:
                    trains[(method, seed, variant)] = _train_job(spec, out, method, seed, datasets[variant])
    return trains


def _train_job(spec: StudySpec, out: Path, method: str, seed: int, dataset: Job) -> Job:
    budget = spec.budgets[method]
    variant = dataset.id.split(".", 1)[1]
    name = f"{method}-seed{seed}" + ("" if variant == "main" else f"-{variant}")
    points = [budget.steps]
    if variant == "main" and method in spec.curve_methods and seed in spec.curve_seeds:
        n = spec.curve_checkpoints
        points = sorted({max(1, round(budget.steps * i / n)) for i in range(1, n + 1)})
    preset = "paper" if budget.preset == "paper" else "quick"
    rate = EST_TRAIN_UPDATES_PER_S.get((budget.sampler_kind, preset))
    if rate is None:
        rate = EST_TRAIN_UPDATES_PER_S[(budget.sampler_kind, "quick")] / EST_PAPER_SLOWDOWN
    return Job(
        f"train.{name}",
        "train",
        "train",
        (dataset.id,),
        {
            "method": method,
            "seed": seed,
            "variant": variant,
            "run_dir": str(out / "runs" / name),
            "data_dir": dataset.params["path"],
            "preset": budget.preset,
            "overrides": budget.overrides,
            "steps": budget.steps,
            "checkpoints": points,
            "config_hash": budget.config_hash,
        },
        EST_JOB_STARTUP_S + budget.steps / rate,
    )


def _evaluation_seconds(episodes: int, horizon: int) -> float:
    return episodes * horizon * EST_EPISODE_FRACTION / EST_EVAL_STEPS_PER_S


def _calibrate_jobs(spec: StudySpec, trains: RunJobs, horizon: int) -> RunJobs:
    """A calibration of C0 on validation seeds after each run of a calibrated method."""
    estimate = (
        EST_JOB_STARTUP_S
        + len(spec.calibrate_budgets)
        * spec.calibrate_episodes
        * horizon
        * EST_EPISODE_FRACTION
        / EST_EVAL_STEPS_PER_S
    )
    jobs: RunJobs = {}
    for (method, seed, variant), train in trains.items():
        if method not in spec.calibrate_methods:
            continue
        suffix = "" if variant == "main" else f"-{variant}"
        jobs[(method, seed, variant)] = Job(
            f"calibrate.{method}-seed{seed}{suffix}",
            "calibrate",
            "calibrate",
            (train.id,),
            {
                "method": method,
                "run_dir": train.params["run_dir"],
                "budgets": list(spec.calibrate_budgets),
                "episodes": spec.calibrate_episodes,
                "start_seed": spec.calibrate_start_seed,
                "setting": "policy-mismatch",
            },
            estimate,
        )
    return jobs


def _evaluation_params(spec: StudySpec, setting: str, main_roads: list[str]) -> dict[str, Any]:
    """How a study setting is evaluated: the evaluator's setting, density factor and roads."""
    params: dict[str, Any] = {
        "setting": setting,
        "evaluate_setting": setting,
        "density_factor": None,
        "roads": None,
        "episodes": spec.episodes,
        "start_seed": spec.start_seed,
    }
    if setting == "stress":
        params.update(evaluate_setting="dynamics-mismatch", density_factor=spec.stress_density_factor)
    elif setting == "road-shift":
        params.update(
            evaluate_setting="dynamics-mismatch", density_factor=1.0, roads=_held_out_roads(spec, main_roads)
        )
    elif setting == "style-shift":
        params.update(evaluate_setting="policy-mismatch")
    return params


def _evaluate_jobs(
    spec: StudySpec,
    out: Path,
    datasets: dict[str, Job],
    evaluated: RunJobs,
    main_roads: list[str],
    horizon: int,
) -> list[Job]:
    """Per setting: every (method, seed) run, then every expert on that setting's dataset."""
    estimate = EST_JOB_STARTUP_S + _evaluation_seconds(spec.episodes, horizon)
    jobs = []
    for setting in spec.settings:
        for method in spec.methods:
            for seed in spec.seeds:
                source = evaluated[(method, seed, _variant_of(setting))]
                params = {
                    **_evaluation_params(spec, setting, main_roads),
                    "method": method,
                    "training_seed": seed,
                    "target": source.params["run_dir"],
                    "data": None,
                    "out": str(out / "evals" / f"{method}-seed{seed}" / f"{setting}.json"),
                }
                if spec.budgets[method].budget_conditioned and method not in spec.calibrate_methods:
                    # Only here, so the inputs (and hashes) of every other evaluation stay as they were.
                    params["uncalibrated"] = True
                job_id = f"evaluate.{method}-seed{seed}.{setting}"
                jobs.append(Job(job_id, "evaluate", "evaluate", (source.id,), params, estimate))
        for method in spec.ensemble_methods:
            # All the method's training seeds acting as one policy (each at its own calibrated C0),
            # once per combination rule.
            sources = [evaluated[(method, seed, _variant_of(setting))] for seed in spec.seeds]
            target = ",".join(source.params["run_dir"] for source in sources)
            deps = tuple(source.id for source in sources)
            for rule in spec.ensemble_actions:
                name = ensemble_method(method, rule)
                params = {
                    **_evaluation_params(spec, setting, main_roads),
                    "method": method,
                    "training_seed": None,
                    "target": target,
                    "ensemble_action": rule,
                    "data": None,
                    "out": str(out / "evals" / name / f"{setting}.json"),
                }
                if spec.budgets[method].budget_conditioned and method not in spec.calibrate_methods:
                    params["uncalibrated"] = True
                job_id = f"evaluate.{name}.{setting}"
                jobs.append(Job(job_id, "evaluate", "evaluate", deps, params, len(sources) * estimate))
        for expert in spec.experts:
            dataset = datasets[_variant_of(setting)]
            params = {
                **_evaluation_params(spec, setting, main_roads),
                "method": expert,
                "training_seed": None,
                "target": expert,
                "data": dataset.params["path"],
                "out": str(out / "evals" / slug(expert) / f"{setting}.json"),
            }
            job_id = f"evaluate.{slug(expert)}.{setting}"
            jobs.append(Job(job_id, "evaluate", "evaluate", (dataset.id,), params, estimate))
    return jobs


def _curve_jobs(spec: StudySpec, out: Path, trains: RunJobs, horizon: int) -> list[Job]:
    """Each saved checkpoint of a curve run, evaluated on the validation seeds."""
    estimate = EST_JOB_STARTUP_S + _evaluation_seconds(spec.curve_episodes, horizon)
    jobs = []
    for method in spec.curve_methods:
        for seed in spec.curve_seeds:
            train = trains[(method, seed, "main")]
            for step in train.params["checkpoints"]:
                view = out / "curves" / f"{method}-seed{seed}" / f"step{step}"
                params = {
                    "method": method,
                    "training_seed": seed,
                    "step": step,
                    "run_dir": train.params["run_dir"],
                    "view_dir": str(view),
                    "episodes": spec.curve_episodes,
                    "start_seed": spec.curve_start_seed,
                    "out": str(view.with_suffix(".json")),
                }
                job_id = f"curve.{method}-seed{seed}.step{step}"
                jobs.append(Job(job_id, "evaluate", "curve", (train.id,), params, estimate))
    return jobs


# ============================================================================================
# selecting and estimating


def jobs_of_methods(plan: list[Job], methods: list[str], study: str) -> list[Job]:
    """The plan's jobs of ``methods`` and every job they depend on, in plan order."""
    known = list(dict.fromkeys(j.params["method"] for j in plan if "method" in j.params))
    unknown = [m for m in methods if m not in known]
    if unknown:
        raise UserError(
            f"--methods: {unknown[0]} is not a method of study {study}; its methods: {', '.join(known)}"
        )
    by_id = {j.id: j for j in plan}
    wanted = {j.id for j in plan if j.params.get("method") in methods}
    pending = list(wanted)
    while pending:
        for dep in by_id[pending.pop()].deps:
            if dep not in wanted:
                wanted.add(dep)
                pending.append(dep)
    return [j for j in plan if j.id in wanted]


def estimate_wall_seconds(jobs: list[Job], workers: int, pending: set[str] | None = None) -> float:
    """Stage by stage: the jobs still to run (``pending``; None: all), spread over ``workers``
    (longest first)."""
    total = 0.0
    for stage in STAGES:
        todo = sorted(
            (j.estimate_s for j in jobs if j.stage == stage and (pending is None or j.id in pending)),
            reverse=True,
        )
        lanes = [0.0] * max(1, min(workers, len(todo) or 1))
        for seconds in todo:
            lanes[lanes.index(min(lanes))] += seconds
        total += max(lanes)
    return total


def format_seconds(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
    if seconds >= 60:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds} s"
