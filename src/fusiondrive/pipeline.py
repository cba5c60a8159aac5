"""The top floor: whole pipelines over collect -> train -> evaluate -> report (docs/study.md).

``fusiondrive study run SPEC --out DIR`` runs a *study*: a dataset (a collect preset, or an
existing directory), methods x training seeds trained on it, every (run, setting) evaluated on
test seeds, validation-seed checkpoint curves, then the results registry
(``DIR/results.jsonl`` / ``results.csv``) and the report built from it.

Every unit of work is a *job* with an id, a directory of its own and a state file
``DIR/jobs/<id>.json``. A job is trusted as finished only if its state says ``done`` *and* the
hash of its inputs (dataset fingerprint, config hash, code version, the fingerprint of the
checkpoint it evaluates, its seeds) still matches; otherwise it runs again, from scratch (or,
for an interrupted training with unchanged inputs, from its last checkpoint). So a study can
be killed anywhere (SIGKILL included) and rerun with the same command: it redoes nothing that
finished and only what depends on a changed input. A failing job is recorded with its one-line
error and does not stop the others; jobs that depend on it are marked blocked.

Jobs run on ``fusiondrive.executor``: local worker processes (``--workers N``; each training job
single-threaded) or Ray actors (``--backend ray --address HOST:PORT``). ``fusiondrive demo``
(``run_demo``) lives here too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer
import yaml

import fusiondrive
from fusiondrive.errors import UserError
from fusiondrive.eval.registry import (
    CONSTRAINTS_JSONL,
    CURVES_JSONL,
    PAPER_SETTINGS,
    RESULTS_JSONL,
    STUDY_FILE,
    STUDY_SETTINGS,
    write_jsonl,
    write_registry,
)
from fusiondrive.spec import (
    CALIBRATION_DIR,
    CALIBRATION_FILE,
    CHECKPOINT_DIR,
    EVAL_SEED_START,
    FINAL_CHECKPOINT,
    LAST_CHECKPOINT,
    METRICS_FILE,
    RUN_FILE,
    VALIDATION_SEED_START,
)

SPEC_DIR = Path(__file__).resolve().parent / "configs" / "study"
BUILTIN_SPECS = ("smoke", "quick", "standard", "paper")
TEST_SEED_START = EVAL_SEED_START  # above every data seed
DEFAULT_EXPERTS = ("expert:cautious", "expert:normal")
JOBS_DIR = "jobs"
LOCK_GRACE_S = 15.0  # how long a job lock of a just-killed study may take to be released
STAGES = ("collect", "train", "calibrate", "evaluate")
# Time estimate (--dry-run) on one core of the 2-core reference machine; rough by design.
# Measured there: collecting 720 state+lidar episodes ran 325 steps/s on 2 workers; 60-episode
# evaluations ran 110-260 env steps/s per job, and an episode lasted 150-230 of 1,000 steps.
EST_COLLECT_STEPS_PER_S = {"bev": 60.0, "no_bev": 160.0}
EST_TRAIN_UPDATES_PER_S = {("transition", "quick"): 35.0, ("sequence", "quick"): 12.0}
EST_PAPER_SLOWDOWN = 4.0  # paper presets: bigger nets and batches
EST_EVAL_STEPS_PER_S = 150.0
EST_JOB_STARTUP_S = 8.0
EST_EPISODE_FRACTION = 0.2  # an episode lasts about this fraction of the horizon


# ============================================================================================
# the spec


@dataclass(frozen=True)
class MethodBudget:
    preset: str  # the study's train.preset unless train.methods.<method>.preset names another
    steps: int  # resolved: preset's unless the spec sets it
    overrides: dict[str, Any]
    config: dict[str, Any]  # the full resolved training config
    config_hash: str
    sampler_kind: str
    budget_conditioned: bool  # its policy takes a cost budget C0 (calibration can choose it)


@dataclass(frozen=True)
class StudySpec:
    name: str
    description: str
    dataset: dict[str, Any]  # {"preset", "episodes", "seed"} or {"path"}
    methods: tuple[str, ...]  # learned methods (registry names)
    experts: tuple[str, ...]  # expert:<level>
    seeds: tuple[int, ...]
    train_preset: str
    budgets: dict[str, MethodBudget]
    settings: tuple[str, ...]
    episodes: int
    start_seed: int
    curve_methods: tuple[str, ...]
    curve_seeds: tuple[int, ...]  # the training seeds whose checkpoints are evaluated
    curve_checkpoints: int
    curve_episodes: int
    curve_start_seed: int
    calibrate_methods: tuple[str, ...]  # runs whose default C0 is chosen on validation seeds
    calibrate_budgets: tuple[float, ...]
    calibrate_episodes: int
    calibrate_start_seed: int
    train_roads: tuple[str, ...]
    drop_level: str
    stress_density_factor: float
    shift_episodes: int | None
    workers: int
    source: str  # the built-in name or the YAML path
    raw: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["budgets"] = {m: dataclasses.asdict(b) for m, b in self.budgets.items()}
        return out


_TOP_KEYS = {
    "name",
    "description",
    "dataset",
    "methods",
    "exclude",
    "experts",
    "seeds",
    "train",
    "evaluate",
    "curves",
    "calibrate",
    "shift",
    "workers",
}


def _fail(source: str, message: str) -> UserError:
    return UserError(f"study spec {source}: {message}")


def _is_real(value: Any) -> bool:
    """A finite number as a spec may write it (YAML booleans are not numbers)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _count(source: str, what: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _fail(source, f"{what} must be an integer >= {minimum}, got {value!r}")
    return value


def _mapping(source: str, what: str, value: Any, keys: set[str]) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _fail(source, f"{what} must be a mapping, got {value!r}")
    unknown = sorted(set(value) - keys)
    if unknown:
        raise _fail(source, f"unknown key(s) {unknown} in {what}; known: {', '.join(sorted(keys))}")
    return value


def _read_spec_file(spec: str | Path) -> tuple[dict[str, Any], str]:
    text_spec = str(spec)
    if text_spec in BUILTIN_SPECS and not Path(text_spec).exists():
        path = SPEC_DIR / f"{text_spec}.yaml"
    else:
        path = Path(text_spec)
        if not path.is_file():
            raise UserError(
                f"study spec {text_spec!r} is neither a built-in ({', '.join(BUILTIN_SPECS)}) nor a YAML file"
            )
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise UserError(f"cannot read study spec {path}: {' '.join(str(err).split())}") from err
    if not isinstance(data, dict):
        raise UserError(f"study spec {path} must be a YAML mapping")
    return data, text_spec


def load_spec(spec: str | Path) -> StudySpec:
    """A built-in name or a YAML path -> a checked ``StudySpec``; any mistake is a one-line UserError."""
    data, source = _read_spec_file(spec)
    return parse_spec(data, source)


def parse_spec(data: dict[str, Any], source: str = "<spec>") -> StudySpec:
    from fusiondrive.algos.registry import list_algorithms
    from fusiondrive.envs import DRIVER_LEVELS
    from fusiondrive.envs.config import ROADS

    _mapping(source, "the spec", data, _TOP_KEYS)
    name = str(data.get("name") or Path(source).stem)
    # ---- dataset
    dataset = dict(_mapping(source, "dataset", data.get("dataset"), {"preset", "episodes", "seed", "path"}))
    if "path" in dataset:
        if set(dataset) != {"path"}:
            raise _fail(source, "dataset: give either path or preset/episodes/seed, not both")
    else:
        from fusiondrive.data.collect import PRESETS as COLLECT_PRESETS

        dataset.setdefault("preset", "quick")
        if dataset["preset"] not in COLLECT_PRESETS:
            raise _fail(
                source, f"unknown collect preset {dataset['preset']!r}; choose {', '.join(COLLECT_PRESETS)}"
            )
        if dataset.get("episodes") is not None:
            _count(source, "dataset.episodes", dataset["episodes"])
        if dataset.get("seed") is not None:
            _count(source, "dataset.seed", dataset["seed"], 0)
    # ---- methods
    algorithms = list_algorithms()
    raw_methods = data.get("methods", "all")
    experts = data.get("experts", list(DEFAULT_EXPERTS))
    if not isinstance(experts, list):
        raise _fail(source, f"experts must be a list of expert:<level>, got {experts!r}")
    if raw_methods == "all":
        names = list(algorithms) + list(experts)
    elif isinstance(raw_methods, list) and raw_methods:
        names = [str(m) for m in raw_methods]
    else:
        raise _fail(source, f"methods must be 'all' or a non-empty list, got {raw_methods!r}")
    exclude = data.get("exclude") or []
    names = [m for m in names if m not in exclude]
    learned, expert_names = [], []
    for method in dict.fromkeys(names):
        if method.startswith("expert:"):
            level = method.split(":", 1)[1]
            if level not in DRIVER_LEVELS:
                raise _fail(source, f"unknown expert {method!r}; use expert:<{'|'.join(DRIVER_LEVELS)}>")
            expert_names.append(method)
        elif method in algorithms:
            learned.append(method)
        else:
            raise _fail(source, f"unknown method {method!r}; known: {', '.join(algorithms)}, expert:<level>")
    if not learned and not expert_names:
        raise _fail(source, "no methods left to run")
    # ---- seeds
    seeds = data.get("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = list(range(_count(source, "seeds", seeds)))
    if not isinstance(seeds, list) or not seeds:
        raise _fail(source, f"seeds must be a count or a non-empty list of training seeds, got {seeds!r}")
    for seed in seeds:
        _count(source, "each training seed", seed, 0)
    if len(set(seeds)) != len(seeds):
        raise _fail(source, f"training seeds {seeds} repeat a seed; each seed must appear once")
    # ---- training budgets
    train = _mapping(source, "train", data.get("train"), {"preset", "steps", "overrides", "methods"})
    preset = train.get("preset", "quick")
    budgets = _resolve_budgets(source, learned, preset, train, algorithms)
    # ---- evaluation
    evaluate = _mapping(source, "evaluate", data.get("evaluate"), {"settings", "episodes", "start_seed"})
    settings = evaluate.get("settings", list(PAPER_SETTINGS))
    if settings == "all":
        settings = list(STUDY_SETTINGS)
    if not isinstance(settings, list) or not settings:
        raise _fail(source, f"evaluate.settings must be a non-empty list or 'all', got {settings!r}")
    for setting in settings:
        if setting not in STUDY_SETTINGS:
            raise _fail(source, f"unknown setting {setting!r}; choose from {', '.join(STUDY_SETTINGS)}")
    settings = list(dict.fromkeys(settings))
    episodes = _count(source, "evaluate.episodes", evaluate.get("episodes", 60))
    start_seed = _count(source, "evaluate.start_seed", evaluate.get("start_seed", TEST_SEED_START), 0)
    # ---- checkpoint curves on validation seeds
    curves = _mapping(
        source, "curves", data.get("curves"), {"methods", "seeds", "checkpoints", "episodes", "start_seed"}
    )
    checkpoints = _count(source, "curves.checkpoints", curves.get("checkpoints", 0), 0)
    curve_methods = curves.get("methods", "all")
    curve_methods = learned if curve_methods == "all" else list(curve_methods or [])
    for method in curve_methods:
        if method not in learned:
            raise _fail(
                source, f"curves.methods names {method!r}, which is not a learned method of this study"
            )
    curve_seeds = curves.get("seeds", "all")
    curve_seeds = list(seeds) if curve_seeds == "all" else curve_seeds
    if not isinstance(curve_seeds, list) or not curve_seeds or any(s not in seeds for s in curve_seeds):
        raise _fail(source, f"curves.seeds must be 'all' or a non-empty list of the training seeds {seeds}")
    if checkpoints == 0:
        curve_methods = []
    curve_episodes = _count(source, "curves.episodes", curves.get("episodes", 6))
    curve_start = _count(source, "curves.start_seed", curves.get("start_seed", VALIDATION_SEED_START), 0)
    # ---- calibration of C0 on validation seeds (fusiondrive calibrate), before evaluation
    calibrate = _mapping(
        source, "calibrate", data.get("calibrate"), {"methods", "budgets", "episodes", "start_seed"}
    )
    conditioned = [m for m in learned if budgets[m].budget_conditioned]
    calibrate_methods = calibrate.get("methods", [])
    calibrate_methods = conditioned if calibrate_methods == "all" else list(calibrate_methods or [])
    for method in calibrate_methods:
        if method not in conditioned:
            raise _fail(
                source,
                f"calibrate.methods names {method!r}, which is not a budget-conditioned learned method of "
                f"this study ({', '.join(conditioned) or 'none'})",
            )
    calibrate_budgets = calibrate.get("budgets", [0, 0.5, 1])
    if (
        not isinstance(calibrate_budgets, list)
        or len(calibrate_budgets) < 2
        or any(not _is_real(b) or b < 0 for b in calibrate_budgets)
    ):
        raise _fail(
            source, f"calibrate.budgets must list at least two budgets >= 0, got {calibrate_budgets!r}"
        )
    calibrate_episodes = _count(source, "calibrate.episodes", calibrate.get("episodes", 20))
    calibrate_start = _count(
        source, "calibrate.start_seed", calibrate.get("start_seed", VALIDATION_SEED_START), 0
    )
    if calibrate_methods and calibrate_start < VALIDATION_SEED_START:
        raise _fail(
            source,
            f"calibrate.start_seed {calibrate_start} is below the validation range "
            f"(>= {VALIDATION_SEED_START}); no test scenario may choose C0",
        )
    # ---- shifts
    shift = _mapping(
        source, "shift", data.get("shift"), {"train_roads", "drop_level", "stress_density_factor", "episodes"}
    )
    train_roads = tuple(shift.get("train_roads", ["straight", "curve", "ramp", "intersection"]))
    unknown_roads = [r for r in train_roads if r not in ROADS]
    if unknown_roads or not train_roads:
        raise _fail(
            source, f"shift.train_roads {list(train_roads)} must be a non-empty subset of {', '.join(ROADS)}"
        )
    drop_level = str(shift.get("drop_level", "cautious"))
    if drop_level not in DRIVER_LEVELS:
        raise _fail(
            source, f"shift.drop_level {drop_level!r} is not a driver level ({', '.join(DRIVER_LEVELS)})"
        )
    factor = shift.get("stress_density_factor", 2.0)
    if not _is_real(factor) or factor <= 0:
        raise _fail(source, f"shift.stress_density_factor must be a positive number, got {factor!r}")
    shift_episodes = shift.get("episodes")
    if shift_episodes is not None:
        _count(source, "shift.episodes", shift_episodes)
    if "path" in dataset and {"road-shift", "style-shift"} & set(settings):
        raise _fail(
            source, "road-shift and style-shift collect their own datasets: give dataset.preset, not a path"
        )
    workers = _count(source, "workers", data.get("workers", 2))
    _check_seed_ranges(
        source,
        start_seed,
        episodes,
        {
            "curves": (curve_start, curve_episodes if curve_methods else 0),
            "calibrate": (calibrate_start, calibrate_episodes if calibrate_methods else 0),
        },
    )
    return StudySpec(
        name=name,
        description=str(data.get("description", "")),
        dataset=dataset,
        methods=tuple(learned),
        experts=tuple(expert_names),
        seeds=tuple(int(s) for s in seeds),
        train_preset=preset,
        budgets=budgets,
        settings=tuple(settings),
        episodes=episodes,
        start_seed=start_seed,
        curve_methods=tuple(curve_methods),
        curve_seeds=tuple(int(s) for s in curve_seeds),
        curve_checkpoints=checkpoints,
        curve_episodes=curve_episodes,
        curve_start_seed=curve_start,
        calibrate_methods=tuple(calibrate_methods),
        calibrate_budgets=tuple(float(b) for b in calibrate_budgets),
        calibrate_episodes=calibrate_episodes,
        calibrate_start_seed=calibrate_start,
        train_roads=train_roads,
        drop_level=drop_level,
        stress_density_factor=float(factor),
        shift_episodes=shift_episodes,
        workers=workers,
        source=source,
        raw=data,
    )


def _check_seed_ranges(
    source: str, start: int, episodes: int, validation: dict[str, tuple[int, int]]
) -> None:
    """Test seeds sit above the data seeds, and no validation range (``{section: (start,
    episodes)}``, 0 episodes = unused) overlaps them."""
    test = range(start, start + episodes)
    if start < TEST_SEED_START:
        raise _fail(
            source,
            f"evaluate.start_seed {start} overlaps the data seeds (< {TEST_SEED_START}); test seeds start at "
            f"{TEST_SEED_START}",
        )
    for section, (vstart, vepisodes) in validation.items():
        if not vepisodes:
            continue
        seeds = range(vstart, vstart + vepisodes)
        if vstart < TEST_SEED_START:
            raise _fail(
                source, f"{section}.start_seed {vstart} overlaps the data seeds (< {TEST_SEED_START})"
            )
        if seeds.start < test.stop and test.start < seeds.stop:
            raise _fail(
                source,
                f"{section} seeds {vstart}..{seeds.stop - 1} overlap the test seeds "
                f"{start}..{test.stop - 1}; "
                f"move evaluate.start_seed or {section}.start_seed (validation seeds start at "
                f"{VALIDATION_SEED_START})",
            )


def _resolve_budgets(
    source: str, learned: list[str], preset: str, train: dict[str, Any], algorithms: dict[str, Any]
) -> dict[str, MethodBudget]:
    from fusiondrive.algos.presets import PRESETS, build_config, config_to_dict, preset_names

    if preset not in PRESETS:
        raise _fail(source, f"unknown train.preset {preset!r}; choose {', '.join(PRESETS)}")
    global_steps = train.get("steps")
    if global_steps is not None:
        _count(source, "train.steps", global_steps)
    global_overrides = train.get("overrides") or {}
    per_method = train.get("methods") or {}
    if not isinstance(per_method, dict):
        raise _fail(source, "train.methods must map method names to {preset, steps, overrides}")
    for method in per_method:
        if method not in algorithms:
            raise _fail(source, f"train.methods names unknown method {method!r}")
    budgets = {}
    for method in learned:
        entry = algorithms[method]
        own = _mapping(
            source, f"train.methods.{method}", per_method.get(method), {"preset", "steps", "overrides"}
        )
        method_preset = own.get("preset", preset)
        if method_preset not in preset_names(entry):
            raise _fail(
                source,
                f"unknown train.methods.{method}.preset {method_preset!r}; choose "
                f"{', '.join(preset_names(entry))}",
            )
        steps = own.get("steps", global_steps)
        if steps is not None:
            _count(source, f"train steps of {method}", steps)
        fields = {f.name for f in dataclasses.fields(entry.cls.config_cls)}
        overrides = {k: v for k, v in global_overrides.items() if k in fields}
        overrides.update(own.get("overrides") or {})
        try:
            built = build_config(entry, method_preset, overrides, steps)
            config = config_to_dict(built)
        except UserError as err:
            raise _fail(source, f"training config of {method}: {err}") from err
        except (TypeError, ValueError) as err:
            raise _fail(source, f"training config of {method}: {err}") from err
        digest = hashlib.sha256(
            json.dumps({"method": method, "config": config}, sort_keys=True, default=str).encode()
        ).hexdigest()[:16]
        budgets[method] = MethodBudget(
            method_preset,
            int(config["steps"]),
            overrides,
            config,
            digest,
            entry.sampler_kind,
            entry.cls.budget_conditioned(built),
        )
    return budgets


# ============================================================================================
# the plan: jobs


@dataclass
class Job:
    id: str
    stage: str  # collect | train | evaluate
    kind: str  # collect | dataset | train | evaluate | curve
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


def _slug(text: str) -> str:
    return text.replace(":", "-").replace("/", "-")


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
            raise _fail(spec.source, f"shift.train_roads {outside} are not roads of the dataset")
        kwargs["roads"] = list(spec.train_roads)
    elif variant == "style-shift":
        levels = [lv for lv in base.level_mixture if lv != spec.drop_level]
        if not levels:
            raise _fail(spec.source, f"dropping {spec.drop_level!r} leaves no driver level to collect")
        kwargs["levels"] = levels
    collection = build_spec(d["preset"], **kwargs)
    return dataclasses.asdict(collection)


def _held_out_roads(spec: StudySpec, main_roads: list[str]) -> list[str]:
    held = [r for r in main_roads if r not in spec.train_roads]
    if not held:
        raise _fail(spec.source, "shift.train_roads covers every road of the dataset; leave at least one out")
    return held


def make_plan(spec: StudySpec, out: Path) -> list[Job]:
    """Every job of the study, in stage order; ids are stable (they name the job directories)."""
    jobs: list[Job] = []
    variants = ["main"]
    if "road-shift" in spec.settings:
        variants.append("road-shift")
    if "style-shift" in spec.settings:
        variants.append("style-shift")
    dataset_jobs: dict[str, Job] = {}
    main_roads: list[str]
    for variant in variants:
        data_dir = out / "data" / variant
        if variant == "main" and "path" in spec.dataset:
            from fusiondrive.data.storage import read_manifest

            manifest = read_manifest(Path(spec.dataset["path"]))
            job = Job(
                f"dataset.{variant}", "collect", "dataset", (), {"path": str(Path(spec.dataset["path"]))}
            )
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
                {"path": str(data_dir), "collection": collection, "workers": spec.workers},
                EST_JOB_STARTUP_S + steps / rate,
            )
            if variant == "main":
                main_roads = list(env["roads"])
        dataset_jobs[variant] = job
        jobs.append(job)
    horizon = _dataset_horizon(spec, dataset_jobs["main"])

    def train_job(method: str, seed: int, variant: str) -> Job:
        budget = spec.budgets[method]
        name = f"{method}-seed{seed}" + ("" if variant == "main" else f"-{variant}")
        points = [budget.steps]
        if variant == "main" and method in spec.curve_methods and seed in spec.curve_seeds:
            n = spec.curve_checkpoints
            points = sorted({max(1, round(budget.steps * i / n)) for i in range(1, n + 1)})
        rate = EST_TRAIN_UPDATES_PER_S[(budget.sampler_kind, "quick")]
        if budget.preset == "paper":
            rate /= EST_PAPER_SLOWDOWN
        return Job(
            f"train.{name}",
            "train",
            "train",
            (dataset_jobs[variant].id,),
            {
                "method": method,
                "seed": seed,
                "variant": variant,
                "run_dir": str(out / "runs" / name),
                "data_dir": dataset_jobs[variant].params["path"],
                "preset": budget.preset,
                "overrides": budget.overrides,
                "steps": budget.steps,
                "checkpoints": points,
                "config_hash": budget.config_hash,
            },
            EST_JOB_STARTUP_S + budget.steps / rate,
        )

    eval_estimate = EST_JOB_STARTUP_S + spec.episodes * horizon * EST_EPISODE_FRACTION / EST_EVAL_STEPS_PER_S
    trains: dict[tuple[str, int, str], Job] = {}
    for method in spec.methods:
        for seed in spec.seeds:
            for variant in variants:
                needs = {
                    "main": any(
                        s in spec.settings for s in ("policy-mismatch", "dynamics-mismatch", "stress")
                    )
                    or (method in spec.curve_methods and seed in spec.curve_seeds),
                    "road-shift": True,
                    "style-shift": True,
                }[variant]
                if needs:
                    trains[(method, seed, variant)] = job = train_job(method, seed, variant)
                    jobs.append(job)

    def evaluation(setting: str) -> dict[str, Any]:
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
                evaluate_setting="dynamics-mismatch",
                density_factor=1.0,
                roads=_held_out_roads(spec, main_roads),
            )
        elif setting == "style-shift":
            params.update(evaluate_setting="policy-mismatch")
        return params

    def variant_of(setting: str) -> str:
        return setting if setting in ("road-shift", "style-shift") else "main"

    # What each evaluation loads: the trained run, or for a calibrated method the same run after
    # its calibration job has written RUN/calibration.json (its default C0).
    evaluated: dict[tuple[str, int, str], Job] = dict(trains)
    calibrate_estimate = (
        EST_JOB_STARTUP_S
        + len(spec.calibrate_budgets)
        * spec.calibrate_episodes
        * horizon
        * EST_EPISODE_FRACTION
        / EST_EVAL_STEPS_PER_S
    )
    for (method, seed, variant), train in trains.items():
        if method not in spec.calibrate_methods:
            continue
        suffix = "" if variant == "main" else f"-{variant}"
        evaluated[(method, seed, variant)] = job = Job(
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
            calibrate_estimate,
        )
        jobs.append(job)

    for setting in spec.settings:
        for method in spec.methods:
            for seed in spec.seeds:
                source_job = evaluated[(method, seed, variant_of(setting))]
                params = {
                    **evaluation(setting),
                    "method": method,
                    "training_seed": seed,
                    "target": source_job.params["run_dir"],
                    "data": None,
                    "out": str(out / "evals" / f"{method}-seed{seed}" / f"{setting}.json"),
                }
                if spec.budgets[method].budget_conditioned and method not in spec.calibrate_methods:
                    # Only here, so the inputs (and hashes) of every other evaluation stay as they were.
                    params["uncalibrated"] = True
                jobs.append(
                    Job(
                        f"evaluate.{method}-seed{seed}.{setting}",
                        "evaluate",
                        "evaluate",
                        (source_job.id,),
                        params,
                        eval_estimate,
                    )
                )
        for expert in spec.experts:
            dataset = dataset_jobs[variant_of(setting)]
            params = {
                **evaluation(setting),
                "method": expert,
                "training_seed": None,
                "target": expert,
                "data": dataset.params["path"],
                "out": str(out / "evals" / _slug(expert) / f"{setting}.json"),
            }
            jobs.append(
                Job(
                    f"evaluate.{_slug(expert)}.{setting}",
                    "evaluate",
                    "evaluate",
                    (dataset.id,),
                    params,
                    eval_estimate,
                )
            )
    curve_estimate = (
        EST_JOB_STARTUP_S + spec.curve_episodes * horizon * EST_EPISODE_FRACTION / EST_EVAL_STEPS_PER_S
    )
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
                jobs.append(
                    Job(
                        f"curve.{method}-seed{seed}.step{step}",
                        "evaluate",
                        "curve",
                        (train.id,),
                        params,
                        curve_estimate,
                    )
                )
    return jobs


def _dataset_horizon(spec: StudySpec, job: Job) -> int:
    if job.kind == "collect":
        return int(job.params["collection"]["env_config"]["horizon"])
    from fusiondrive.data.storage import read_manifest

    return int(read_manifest(Path(job.params["path"]))["env_config"].get("horizon", 1000))


# ============================================================================================
# job state


def _now() -> str:
    return _dt.datetime.now().isoformat(timespec="seconds")


def _state_path(out: Path, job_id: str) -> Path:
    return out / JOBS_DIR / f"{job_id}.json"


def read_state(out: Path, job_id: str) -> dict[str, Any] | None:
    path = _state_path(out, job_id)
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _write_state(out: Path, job_id: str, state: dict[str, Any]) -> None:
    from fusiondrive.eval.evaluate import atomic_write_bytes

    atomic_write_bytes(
        _state_path(out, job_id), (json.dumps(state, indent=1, sort_keys=True) + "\n").encode()
    )


def _hash(inputs: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


def job_inputs(job: Job, dep_states: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Everything a job's result depends on; its hash decides whether a finished job is still valid."""
    code = fusiondrive.__version__
    p = job.params
    if job.kind == "collect":
        return {"kind": "collect", "collection": p["collection"], "code": code}
    if job.kind == "dataset":
        return {"kind": "dataset", "path": p["path"]}
    dep = dep_states[job.deps[0]]["output"]
    if job.kind == "train":
        return {
            "kind": "train",
            "method": p["method"],
            "seed": p["seed"],
            "config_hash": p["config_hash"],
            "checkpoints": p["checkpoints"],
            "dataset_fingerprint": dep["dataset_fingerprint"],
            "code": code,
        }
    if job.kind == "calibrate":
        keys = ("budgets", "episodes", "start_seed", "setting")
        return {
            "kind": "calibrate",
            "checkpoint": dep["checkpoint_fingerprint"],
            **{k: p[k] for k in keys},
            "code": code,
        }
    if job.kind == "evaluate":
        target = dep.get("checkpoint_fingerprint") or dep.get("dataset_fingerprint")
        keys = ("setting", "evaluate_setting", "density_factor", "roads", "episodes", "start_seed", "method")
        calibrated = {"cost_budget": dep["cost_budget"]} if "cost_budget" in dep else {}
        return {"kind": "evaluate", "target": target, **{k: p[k] for k in keys}, **calibrated, "code": code}
    if job.kind == "curve":
        fingerprint = dep["snapshots"][str(p["step"])]
        return {
            "kind": "curve",
            "snapshot": fingerprint,
            "episodes": p["episodes"],
            "start_seed": p["start_seed"],
            "code": code,
        }
    raise ValueError(f"unknown job kind {job.kind!r}")


def _output_exists(job: Job, state: dict[str, Any]) -> bool:
    output = state.get("output") or {}
    if job.kind in ("collect", "dataset"):
        return (Path(job.params["path"]) / "manifest.json").is_file()
    if job.kind == "train":
        return (Path(job.params["run_dir"]) / CHECKPOINT_DIR / FINAL_CHECKPOINT).is_file()
    if job.kind == "calibrate":
        return (Path(job.params["run_dir"]) / CALIBRATION_FILE).is_file()
    return Path(output.get("eval_file", job.params["out"])).is_file()


def _lock_is_held(path: Path) -> bool:
    import fcntl

    if not path.exists():
        return False
    with path.open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
    return False


@dataclass
class JobStatus:
    job: Job
    status: str  # done | running | failed | blocked | to do
    note: str = ""
    state: dict[str, Any] | None = None
    inputs: dict[str, Any] | None = None


def job_statuses(out: Path, jobs: list[Job]) -> dict[str, JobStatus]:
    """The effective status of every job: its state file checked against its current inputs."""
    result: dict[str, JobStatus] = {}
    for job in jobs:
        state = read_state(out, job.id)
        if _lock_is_held(out / JOBS_DIR / f"{job.id}.lock"):
            result[job.id] = JobStatus(job, "running", "", state)
            continue
        deps = [result[d] for d in job.deps]
        if any(d.status != "done" for d in deps):
            waiting = [d.job.id for d in deps if d.status != "done"]
            bad = [d.job.id for d in deps if d.status in ("failed", "blocked")]
            if bad:
                result[job.id] = JobStatus(job, "blocked", f"needs {bad[0]}", state)
            else:
                note = "interrupted" if state and state.get("status") == "running" else ""
                result[job.id] = JobStatus(job, "to do", note or f"after {waiting[0]}", state)
            continue
        inputs = job_inputs(job, {d.job.id: d.state for d in deps if d.state})
        digest = _hash(inputs)
        if state is None:
            result[job.id] = JobStatus(job, "to do", "", None, inputs)
        elif state.get("inputs_hash") != digest:
            result[job.id] = JobStatus(job, "to do", "inputs changed", state, inputs)
        elif state.get("status") == "done" and _output_exists(job, state):
            result[job.id] = JobStatus(job, "done", "", state, inputs)
        elif state.get("status") == "failed":
            result[job.id] = JobStatus(job, "failed", state.get("error", ""), state, inputs)
        else:
            note = "interrupted" if state.get("status") == "running" else "output missing"
            result[job.id] = JobStatus(job, "to do", note, state, inputs)
    return result


# ============================================================================================
# running one job (in a worker: a local process or a Ray actor)


def _init_job_worker(threads: int) -> dict[str, Any]:
    """Executor ``init_fn``: single-threaded torch; allowed to start the episode workers of its jobs."""
    import multiprocessing as mp

    process = mp.current_process()
    if process.daemon:
        # Local executor workers are daemonic, and daemonic processes may not start children;
        # collection and evaluation jobs start their own simulator workers. Those die with this
        # worker (the executor arms a parent-death signal in every worker it starts).
        process.daemon = False
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    import torch

    torch.set_num_threads(threads)
    return {"threads": threads}


def _one_line(err: BaseException) -> str:
    if isinstance(err, UserError):
        return str(err)
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}"[:500]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return "sha256:" + digest.hexdigest()


def weights_fingerprint(path: Path) -> str:
    """A hash of a checkpoint's content (step, config, every tensor of the model and optimizers).

    ``torch.save`` bytes differ between two processes saving identical state, so the file's
    sha256 would call a bit-identical retraining "changed"; this hash does not.
    """
    import numpy as np
    import torch

    from fusiondrive.algos.runs import load_checkpoint

    payload = load_checkpoint(path, "cpu")
    digest = hashlib.sha256()

    def feed(value: Any, name: str) -> None:
        if isinstance(value, dict):
            for key in sorted(value, key=str):
                feed(value[key], f"{name}/{key}")
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                feed(item, f"{name}[{i}]")
        elif isinstance(value, torch.Tensor):
            tensor = value.detach().cpu().contiguous()
            digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
        elif isinstance(value, np.ndarray):
            digest.update(
                f"{name}:{value.dtype}:{value.shape}".encode() + np.ascontiguousarray(value).tobytes()
            )
        else:
            digest.update(f"{name}={value!r}".encode())

    feed({k: payload[k] for k in ("step", "config", "algo_state") if k in payload}, "")
    return "weights:" + digest.hexdigest()


def run_job(worker: dict[str, Any], task: dict[str, Any]) -> dict[str, Any]:
    """Executor ``task_fn``: run one job under its lock, record its state; never raises."""
    import fcntl

    out = Path(task["out"])
    job = Job.from_dict(task["job"])
    lock_path = out / JOBS_DIR / f"{job.id}.lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with lock_path.open("a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return {"id": job.id, "status": "failed", "error": "the job is running in another process"}
        previous = read_state(out, job.id) or {}
        same_inputs = previous.get("inputs_hash") == task["inputs_hash"]
        state = {
            "id": job.id,
            "kind": job.kind,
            "status": "running",
            "inputs": task["inputs"],
            "inputs_hash": task["inputs_hash"],
            "started": _now(),
            "attempt": int(previous.get("attempt", 0)) + 1 if same_inputs else 1,
            "pid": os.getpid(),
        }
        _write_state(out, job.id, state)
        started = time.perf_counter()
        try:
            output = _RUNNERS[job.kind](job, worker, resume=same_inputs)
        except Exception as err:  # a failed job is recorded and the study goes on
            if job.kind in ("calibrate", "evaluate", "curve"):
                with contextlib.suppress(Exception):
                    _drop_cached_env()  # it may be in a bad state after a failure
            state.update(
                status="failed", error=_one_line(err), finished=_now(), seconds=time.perf_counter() - started
            )
            _write_state(out, job.id, state)
            return {"id": job.id, "status": "failed", "error": state["error"], "seconds": state["seconds"]}
        state.update(status="done", output=output, finished=_now(), seconds=time.perf_counter() - started)
        state.pop("error", None)
        _write_state(out, job.id, state)
        return {"id": job.id, "status": "done", "seconds": state["seconds"]}


def _run_collect(job: Job, worker: dict[str, Any], resume: bool) -> dict[str, Any]:
    from fusiondrive.data import OfflineDataset
    from fusiondrive.data.collect import CollectionSpec, collect
    from fusiondrive.executor import ExecutorConfig

    path = Path(job.params["path"])
    if not resume and path.exists():
        shutil.rmtree(path)  # another collection spec: start over (collect resumes only the same one)
    spec = CollectionSpec(**job.params["collection"])
    collect(
        spec,
        path,
        executor=ExecutorConfig(workers=job.params["workers"]),
        created_by=f"fusiondrive study ({job.id})",
        progress=False,
    )
    return {"dataset_fingerprint": str(OfflineDataset(path).fingerprint), "path": str(path)}


def _run_dataset(job: Job, worker: dict[str, Any], resume: bool) -> dict[str, Any]:
    from fusiondrive.data import OfflineDataset

    return {
        "dataset_fingerprint": str(OfflineDataset(job.params["path"]).fingerprint),
        "path": job.params["path"],
    }


def _copy_atomic(source: Path, target: Path) -> None:
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)


def _run_train(job: Job, worker: dict[str, Any], resume: bool) -> dict[str, Any]:
    from fusiondrive.algos.trainer import train

    p = job.params
    run = Path(p["run_dir"])
    ckpt = run / CHECKPOINT_DIR
    data_dir = job_dep_path(job)
    if run.exists() and (
        not resume or not (run / RUN_FILE).is_file() or not (ckpt / LAST_CHECKPOINT).is_file()
    ):
        shutil.rmtree(run)  # inputs changed, or killed before the first checkpoint: start over
    snapshots = {}
    for step in p["checkpoints"]:
        snapshot = ckpt / f"step{step}.pt"
        if not snapshot.is_file():
            has_run = (run / RUN_FILE).is_file()
            train(
                p["method"],
                data_dir,
                run,
                preset=p["preset"],
                steps=p["steps"],
                seed=p["seed"],
                device=worker.get("device", "cpu"),
                resume=has_run,
                overrides=None if has_run else dict(p["overrides"]),
                progress=False,
                threads=worker["threads"],
                stop_at=step,
            )
            # Each segment stops inside the one run (its lr schedule spans all of it) on the
            # weights an uninterrupted run has at that step (resume-exact).
            _copy_atomic(ckpt / LAST_CHECKPOINT, snapshot)
        snapshots[str(step)] = weights_fingerprint(snapshot)
    return {
        "run_dir": str(run),
        "checkpoint_fingerprint": weights_fingerprint(ckpt / FINAL_CHECKPOINT),
        "snapshots": snapshots,
        "git_commit": _git_commit(),
    }


def job_dep_path(job: Job) -> str:
    return job.params["data_dir"]


class _KeptEnv:
    """A simulator the job worker keeps between evaluation jobs: ``close`` is left to the cache."""

    def __init__(self, env: Any):
        self._env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def close(self) -> None:
        pass


_ENV_CACHE: dict[str, Any] = {}


def _cached_env(env_config: dict[str, Any]) -> Any:
    """One simulator per job worker, rebuilt only when the env config changes.

    An episode is a pure function of (env config, scenario seed, road, policy), so reusing the
    simulator of the previous evaluation job gives the same records and saves its start-up
    (several seconds per job, most of a small evaluation). MetaDrive allows one engine per
    process: the old one is closed before another is built.
    """
    from fusiondrive.envs import make_safe_drive_env

    key = json.dumps(env_config, sort_keys=True)
    if _ENV_CACHE.get("key") != key:
        old = _ENV_CACHE.pop("env", None)
        _ENV_CACHE.pop("key", None)
        if old is not None:
            old.close()
        _ENV_CACHE["env"] = make_safe_drive_env(env_config)
        _ENV_CACHE["key"] = key
    return _KeptEnv(_ENV_CACHE["env"])


def _drop_cached_env() -> None:
    old = _ENV_CACHE.pop("env", None)
    _ENV_CACHE.pop("key", None)
    if old is not None:
        old.close()


def _run_evaluate(job: Job, worker: dict[str, Any], resume: bool) -> dict[str, Any]:
    from fusiondrive.eval.evaluate import evaluate

    p = job.params
    leftover = Path(p["target"]) / CALIBRATION_FILE
    if p.get("uncalibrated") and leftover.is_file():
        # load_policy would silently take its C0 although the spec no longer calibrates this method.
        raise UserError(
            f"{leftover} is left from an earlier calibration of {p['method']}, which the spec no longer "
            f"calibrates; delete it (and {leftover.parent / CALIBRATION_DIR}) or add {p['method']} to "
            "calibrate.methods"
        )
    evaluate(
        p["target"],
        p["evaluate_setting"],
        p["episodes"],
        p["start_seed"],
        roads=p["roads"],
        workers=1,
        out=p["out"],
        data=p["data"],
        density_factor=p["density_factor"],
        verbose=False,
        in_process=True,
        env_factory=_cached_env,
    )
    return {"eval_file": p["out"], "git_commit": _git_commit()}


def _run_calibrate(job: Job, worker: dict[str, Any], resume: bool) -> dict[str, Any]:
    from fusiondrive.eval.calibrate import calibrate

    p = job.params
    run = Path(p["run_dir"])
    if not resume:  # new weights or new candidates: this job's earlier sweep points do not apply
        shutil.rmtree(run / CALIBRATION_DIR, ignore_errors=True)
        (run / CALIBRATION_FILE).unlink(missing_ok=True)
    chosen = calibrate(
        run,
        p["budgets"],
        p["episodes"],
        p["start_seed"],
        p["setting"],
        workers=1,
        verbose=False,
        in_process=True,
        env_factory=_cached_env,
    )
    return {
        "run_dir": str(run),
        "checkpoint_fingerprint": weights_fingerprint(run / CHECKPOINT_DIR / FINAL_CHECKPOINT),
        "cost_budget": chosen["cost_budget"],
        "calibration_file": str(run / CALIBRATION_FILE),
        "git_commit": _git_commit(),
    }


def _run_curve(job: Job, worker: dict[str, Any], resume: bool) -> dict[str, Any]:
    from fusiondrive.eval.evaluate import evaluate

    p = job.params
    view = Path(p["view_dir"])
    if view.exists():
        shutil.rmtree(view)
    (view / CHECKPOINT_DIR).mkdir(parents=True)
    # A run directory whose final weights are this checkpoint: evaluate loads it like any run.
    shutil.copyfile(Path(p["run_dir"]) / RUN_FILE, view / RUN_FILE)
    snapshot = Path(p["run_dir"]) / CHECKPOINT_DIR / f"step{p['step']}.pt"
    try:
        os.link(snapshot, view / CHECKPOINT_DIR / FINAL_CHECKPOINT)
    except OSError:
        shutil.copyfile(snapshot, view / CHECKPOINT_DIR / FINAL_CHECKPOINT)
    evaluate(
        str(view),
        "policy-mismatch",
        p["episodes"],
        p["start_seed"],
        workers=1,
        out=p["out"],
        verbose=False,
        in_process=True,
        env_factory=_cached_env,
    )
    return {"eval_file": p["out"], "git_commit": _git_commit()}


_RUNNERS = {
    "collect": _run_collect,
    "dataset": _run_dataset,
    "train": _run_train,
    "calibrate": _run_calibrate,
    "evaluate": _run_evaluate,
    "curve": _run_curve,
}


# ============================================================================================
# running a study


@dataclass
class StudyResult:
    out: Path
    done: int
    failed: list[str]
    blocked: list[str]
    rows: int
    seconds: float
    report: Path | None

    @property
    def exit_code(self) -> int:
        return 1 if self.failed or self.blocked else 0


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "")


@contextlib.contextmanager
def _study_lock(out: Path):
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    with (out / ".study.lock").open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            raise UserError(
                f"another `fusiondrive study run` is using {out}; wait for it or stop it"
            ) from err
        yield


def _methods_option(value: str | None, hint: str) -> list[str] | None:
    """``--methods a,b`` of `study run` and `study import`: the names, or None when not given."""
    if value is None:
        return None
    names = [m.strip() for m in value.split(",") if m.strip()]
    if not names:
        raise UserError(f"--methods is empty; {hint}")
    return names


def _format_seconds(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
    if seconds >= 60:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds} s"


def estimate_wall_seconds(
    jobs: list[Job], workers: int, statuses: dict[str, JobStatus] | None = None
) -> float:
    """Stage by stage: the jobs still to run, spread over ``workers`` (longest first)."""
    total = 0.0
    for stage in STAGES:
        todo = sorted(
            (
                j.estimate_s
                for j in jobs
                if j.stage == stage and (statuses is None or statuses[j.id].status != "done")
            ),
            reverse=True,
        )
        lanes = [0.0] * max(1, min(workers, len(todo) or 1))
        for seconds in todo:
            lanes[lanes.index(min(lanes))] += seconds
        total += max(lanes)
    return total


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


def print_plan(spec: StudySpec, jobs: list[Job], out: Path, workers: int) -> None:
    statuses = job_statuses(out, jobs) if out.exists() else None
    print(f"study {spec.name} ({spec.source}) -> {out}")
    if spec.description:
        print(f"  {spec.description}")
    print(f"  methods: {', '.join(spec.methods + spec.experts)}")
    print(
        f"  training seeds: {list(spec.seeds)}; preset {spec.train_preset}; "
        f"settings: {', '.join(spec.settings)}"
    )
    print(
        f"  test seeds {spec.start_seed}..{spec.start_seed + spec.episodes - 1} ({spec.episodes} per setting)"
        + (
            f"; validation seeds {spec.curve_start_seed}.."
            f"{spec.curve_start_seed + spec.curve_episodes - 1} at "
            f"{spec.curve_checkpoints} checkpoints (training seeds {list(spec.curve_seeds)}) of "
            f"{', '.join(spec.curve_methods)}"
            if spec.curve_methods
            else ""
        )
    )
    print(f"{'job':<52}{'status':<10}{'estimate':>12}")
    for job in jobs:
        status = "to do" if statuses is None else statuses[job.id].status
        print(f"{job.id:<52}{status:<10}{_format_seconds(job.estimate_s):>12}")
    counts = {stage: sum(1 for j in jobs if j.stage == stage) for stage in STAGES}
    remaining = estimate_wall_seconds(jobs, workers, statuses)
    print(
        f"{len(jobs)} jobs ({', '.join(f'{n} {s}' for s, n in counts.items())}); estimated wall time with "
        f"{workers} workers: {_format_seconds(remaining)} (rough: per-job rates measured on a 2-core machine)"
    )


def run_study(
    spec_arg: str | Path,
    out: str | Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    threads: int = 1,
    device: str = "cpu",
    dry_run: bool = False,
    report: bool = True,
    train_gpus: float | None = None,
    methods: list[str] | None = None,
) -> StudyResult | None:
    """Run (or finish) a study; returns None for ``dry_run``. Bad specs fail before any job runs.

    ``train_gpus``: the GPUs each training job asks Ray for (it then trains on ``cuda``); None
    asks for one when the Ray cluster has any GPU, and for none on the local backend.
    ``methods``: run only these methods' jobs (and the data they need); the registry keeps every
    other method's rows as they are. This is how a committed study is updated for one changed
    method on a clone that has its registry but none of its job states or run directories."""
    from fusiondrive.executor import ExecutorConfig

    spec = load_spec(spec_arg)
    out = Path(out)
    workers = spec.workers if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers!r}")
    if threads < 1:
        raise UserError(f"--threads must be >= 1, got {threads}")
    if train_gpus is not None and (not math.isfinite(train_gpus) or train_gpus < 0):
        raise UserError(f"--train-gpus must be a number >= 0, got {train_gpus!r}")
    ExecutorConfig(
        backend=backend, workers=workers, address=address, gpus_per_worker=train_gpus or 0.0
    ).validate()
    plan = make_plan(spec, out)
    jobs = plan if methods is None else jobs_of_methods(plan, methods, spec.name)
    if dry_run:
        print_plan(spec, jobs, out, workers)
        return None
    started = time.perf_counter()
    with _study_lock(out):
        command = (
            f"fusiondrive study run {spec.source} --out {out} --workers {workers}"
            + (f" --backend ray --address {address}" if backend == "ray" else "")
            + (f" --methods {','.join(methods)}" if methods is not None else "")
        )
        previous = _read_study(out)
        commands = list(dict.fromkeys([*(previous or {}).get("commands", []), command]))
        study = {
            "schema": "fusiondrive.study",
            "schema_version": 1,
            "spec": spec.to_dict(),
            "jobs": [j.to_dict() for j in plan],
            "commands": commands,
            "updated": _now(),
        }
        from fusiondrive.eval.evaluate import atomic_write_bytes

        atomic_write_bytes(out / STUDY_FILE, (json.dumps(study, indent=1, default=str) + "\n").encode())
        print(f"study {spec.name}: {len(jobs)} jobs -> {out}", flush=True)
        if train_gpus is None:
            from fusiondrive.executor import ray_cluster_gpus

            train_gpus = 1.0 if backend == "ray" and ray_cluster_gpus(address) > 0 else 0.0
        if train_gpus > 0:
            print(f"training jobs ask Ray for {train_gpus:g} GPU each and train on cuda", flush=True)
        worker = {"threads": threads, "device": device}
        for stage in STAGES:
            gpus = train_gpus if stage == "train" else 0.0
            stage_worker = {**worker, "device": "cuda"} if gpus > 0 else worker
            _run_stage(stage, jobs, out, workers, backend, address, stage_worker, gpus)
        statuses = job_statuses(out, jobs)
        rows = _write_results(out, jobs, statuses, plan, methods)
        failed = [i for i, s in statuses.items() if s.status == "failed"]
        blocked = [i for i, s in statuses.items() if s.status == "blocked"]
        done = sum(1 for s in statuses.values() if s.status == "done")
        index = None
        if report and rows:
            from fusiondrive.eval.registry import build_study_report

            index = build_study_report(out, out / "report")
        seconds = time.perf_counter() - started
        print(
            f"study {spec.name}: {done}/{len(jobs)} jobs done, {len(failed)} failed, {len(blocked)} blocked; "
            f"{rows} result rows in {out / RESULTS_JSONL}; {_format_seconds(seconds)}",
            flush=True,
        )
        for job_id in failed:
            print(f"  failed: {job_id}: {statuses[job_id].note}", flush=True)
        if index is not None:
            print(f"report: {index}", flush=True)
        return StudyResult(out, done, failed, blocked, rows, seconds, index)


def _read_study(out: Path) -> dict[str, Any] | None:
    try:
        return json.loads((out / STUDY_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _run_stage(
    stage: str,
    jobs: list[Job],
    out: Path,
    workers: int,
    backend: str,
    address: str | None,
    worker: dict,
    gpus_per_job: float = 0.0,
) -> None:
    from fusiondrive.executor import ExecutorConfig, WorkerCrashError, run_tasks

    statuses = job_statuses(out, jobs)
    # A study killed a moment ago: its workers get their parent-death signal at once, but the
    # kernel may release their job locks a little later. Give them that moment.
    deadline = time.monotonic() + LOCK_GRACE_S
    while time.monotonic() < deadline and any(
        s.status == "running" and s.job.stage == stage for s in statuses.values()
    ):
        time.sleep(0.5)
        statuses = job_statuses(out, jobs)
    tasks = []
    for job in jobs:
        if job.stage != stage:
            continue
        status = statuses[job.id]
        if status.status == "done":
            continue
        if status.status == "blocked":
            print(f"  blocked: {job.id} ({status.note})", flush=True)
            continue
        if status.status == "running":
            print(f"  skipped: {job.id} is running in another process", flush=True)
            continue
        if status.inputs is None:  # a dependency did not finish in this run
            print(f"  skipped: {job.id} ({status.note})", flush=True)
            continue
        tasks.append(
            {
                "out": str(out),
                "job": job.to_dict(),
                "inputs": status.inputs,
                "inputs_hash": _hash(status.inputs),
            }
        )
    if not tasks:
        return
    print(f"== {stage}: {len(tasks)} jobs on {min(workers, len(tasks))} {backend} workers", flush=True)
    import functools

    init = functools.partial(_init_job_worker, worker["threads"])
    done = 0
    while tasks:
        config = ExecutorConfig(
            backend=backend,
            workers=min(workers, len(tasks)),
            address=address,
            max_retries=1,
            gpus_per_worker=gpus_per_job,
        )
        finished: set[int] = set()
        try:
            with run_tasks(init, functools.partial(_run_job_with, worker), tasks, config) as task_run:
                for index, result in task_run:
                    finished.add(index)
                    done += 1
                    status = result["status"]
                    note = (
                        f" in {result.get('seconds', 0):.0f} s"
                        if status == "done"
                        else f": {result['error']}"
                    )
                    print(f"  [{stage}] {result['id']}: {status}{note}", flush=True)
        except WorkerCrashError as err:
            match = re.search(r"task (\d+) killed", str(err))
            crashed = int(match.group(1)) if match else None
            if crashed is None or crashed in finished:
                raise
            job_id = tasks[crashed]["job"]["id"]
            state = read_state(out, job_id) or {"id": job_id}
            state.update(
                status="failed",
                error=f"its worker process died: {_one_line(err)}",
                finished=_now(),
                inputs_hash=tasks[crashed]["inputs_hash"],
                inputs=tasks[crashed]["inputs"],
            )
            _write_state(out, job_id, state)
            print(f"  [{stage}] {job_id}: failed: worker died", flush=True)
            finished.add(crashed)
        tasks = [t for i, t in enumerate(tasks) if i not in finished]


def _run_job_with(
    worker_extra: dict[str, Any], worker: dict[str, Any], task: dict[str, Any]
) -> dict[str, Any]:
    return run_job({**worker, **worker_extra}, task)


# The provenance columns of every registry row, in their column order (registry.registry_row
# adds them after the evaluation's own columns); a study job or an import fills what it knows.
PROVENANCE_KEYS = (
    "git_commit",
    "job",
    "eval_file",
    "recorded_at",
    "weights_fingerprint",
    "config_hash",
    "preset",
    "steps",
    "overrides",
    "train_job",
    "train_wall_s",
    "data_variant",
)


def _provenance(**known: Any) -> dict[str, Any]:
    unknown = set(known) - set(PROVENANCE_KEYS)
    if unknown:
        raise ValueError(f"not provenance columns: {sorted(unknown)}")
    return {key: known.get(key) for key in PROVENANCE_KEYS}


def _write_results(
    out: Path,
    jobs: list[Job],
    statuses: dict[str, JobStatus],
    plan: list[Job],
    methods: list[str] | None = None,
) -> int:
    """The registry from the finished jobs; with ``methods`` (``run_study(methods=...)``) only
    those methods' rows, curves and traces are rebuilt and the other methods' are kept."""
    from fusiondrive.eval.evaluate import load_evaluation
    from fusiondrive.eval.registry import constraint_trace, read_jsonl, registry_row

    commit = _git_commit()
    by_id = {j.id: j for j in jobs}
    rows, curves, traces = [], [], []
    for job in jobs:
        status = statuses[job.id]
        if job.kind == "train" and status.status == "done":
            p = job.params
            traces += constraint_trace(p["method"], p["seed"], Path(p["run_dir"]) / METRICS_FILE)
        if job.kind not in ("evaluate", "curve") or status.status != "done":
            continue
        evaluation = load_evaluation(status.state["output"]["eval_file"])
        dep = statuses[job.deps[0]]
        dep_job = by_id[job.deps[0]]
        if dep_job.kind == "calibrate":  # provenance of the weights: the run's training job
            dep = statuses[dep_job.deps[0]]
            dep_job = by_id[dep_job.deps[0]]
        if job.kind == "curve":
            overall = evaluation["aggregates"]["overall"]
            seeds = evaluation["config"]["seeds"]
            curves.append(
                {
                    "method": job.params["method"],
                    "training_seed": job.params["training_seed"],
                    "step": job.params["step"],
                    "episodes": overall["episodes"],
                    "success_rate": overall["success_rate"]["mean"],
                    "reward": overall["reward"]["mean"],
                    "cost": overall["cost"]["mean"],
                    "eval_seed_start": seeds[0],
                    "eval_seed_end": seeds[-1],
                }
            )
            continue
        provenance = _provenance(
            git_commit=status.state["output"].get("git_commit", commit),  # when it was evaluated
            job=job.id,
            eval_file=status.state["output"]["eval_file"],
            recorded_at=status.state.get("finished"),
        )
        if dep_job.kind == "train":
            provenance.update(
                weights_fingerprint=dep.state["output"]["checkpoint_fingerprint"],
                config_hash=dep_job.params["config_hash"],
                preset=dep_job.params["preset"],
                steps=dep_job.params["steps"],
                overrides=json.dumps(dep_job.params["overrides"], sort_keys=True),
                train_job=dep_job.id,
                train_wall_s=dep.state.get("seconds"),
                data_variant=dep_job.params["variant"],
            )
        else:
            provenance["data_variant"] = dep_job.id.split(".", 1)[1]
        rows.append(registry_row(evaluation, job.params["setting"], provenance))
    if methods is not None:
        kept = [r for r in read_jsonl(out / RESULTS_JSONL) if r["method"] not in methods]
        order = {j.id: i for i, j in enumerate(plan)}
        rows = sorted(kept + rows, key=lambda r: order.get(r.get("job"), len(order)))
        curves += [c for c in read_jsonl(out / CURVES_JSONL) if c["method"] not in methods]
        traces = [t for t in read_jsonl(out / CONSTRAINTS_JSONL) if t["method"] not in methods] + traces
    write_registry(out, rows)
    write_jsonl(
        out / CURVES_JSONL, sorted(curves, key=lambda c: (c["method"], c["training_seed"], c["step"]))
    )
    write_jsonl(out / CONSTRAINTS_JSONL, sorted(traces, key=lambda t: (t["method"], t["training_seed"])))
    return len(rows)


def _run_commands(run_dir: Path, info: Any, record: dict[str, Any]) -> list[str]:
    """The collection and training commands behind a run, rebuilt from what it recorded: the
    dataset manifest's ``created_by`` and ``fusiondrive train`` with every config value that
    differs from the preset as ``--set``."""
    from fusiondrive.algos.presets import build_config, config_to_dict
    from fusiondrive.algos.registry import get_algorithm

    commands = []
    manifest = Path(info.dataset_path) / "manifest.json"
    if manifest.is_file():
        created_by = json.loads(manifest.read_text()).get("created_by")
        if created_by:
            commands.append(str(created_by))
    preset_config = config_to_dict(build_config(get_algorithm(info.algo), info.preset))
    sets = [
        f"--set {key}={json.dumps(value) if not isinstance(value, str) else value}"
        for key, value in info.config.items()
        if key != "steps" and preset_config.get(key) != value
    ]
    steps = int(info.config.get("steps", 0))
    parts = [
        f"fusiondrive train {info.algo} --data {info.dataset_path} --out {run_dir} --preset {info.preset}",
        f"--seed {info.seed} --threads 1",
        *([f"--steps {steps}"] if steps != preset_config.get("steps") else []),
        *sets,
    ]
    commands.append(" ".join(parts))
    return commands


def import_evaluations(
    inputs: list[str],
    out: str | Path,
    name: str | None = None,
    method_from_run: bool = False,
    methods: list[str] | None = None,
) -> int:
    """A registry from evaluations run by hand (``fusiondrive evaluate``), for ``report DIR``.

    ``inputs`` are evaluation JSON files, directories holding them, or study directories. Each
    evaluation becomes one registry row with its own provenance (its command, the run's preset,
    steps and config from ``run.json``). A study directory contributes its registry's rows as
    they are (provenance included) and its commands; ``methods`` keeps only those methods' rows
    of the study directories. Two rows for one (method, training seed, setting) are refused.
    ``out`` must be new or a previous import: nothing else is overwritten. With
    ``method_from_run`` a run's rows are named after its directory instead of its algorithm
    (variants of one algorithm trained with different ``--set``, e.g. a ladder); runs named
    ``NAME-s<training seed>`` pool as the seeds of ``NAME``. Returns the number of rows.
    """
    from fusiondrive.algos import runs
    from fusiondrive.eval.evaluate import load_evaluation
    from fusiondrive.eval.registry import is_study_dir, read_jsonl, registry_row

    out = Path(out)
    marker = out / STUDY_FILE
    if out.exists() and any(out.iterdir()):
        previous = json.loads(marker.read_text()) if marker.is_file() else {}
        if previous.get("imported") is not True:
            raise UserError(f"--out {out} exists and is not an imported registry; choose a new directory")
    files: list[Path] = []
    studies: list[Path] = []
    for item in inputs:
        path = Path(item)
        if is_study_dir(path):
            if path.resolve() == out.resolve():
                raise UserError(f"{path} is --out itself; import from another study directory")
            if not (path / RESULTS_JSONL).is_file():
                raise UserError(f"study {path} has no {RESULTS_JSONL} yet; finish it with `study run`")
            studies.append(path)
        elif path.is_dir():
            files.extend(sorted(p for p in path.glob("*.json") if not p.name.startswith(".")))
        elif path.is_file():
            files.append(path)
        else:
            raise UserError(
                f"{path} does not exist; pass evaluation JSON files, directories of them or study directories"
            )
    if methods is not None and not studies:
        raise UserError("--methods selects rows of study directories, and no input is one")
    if not files and not studies:
        raise UserError("no evaluation JSON files among the inputs")
    commit = _git_commit()
    rows, commands = [], []
    registries = {study_dir: read_jsonl(study_dir / RESULTS_JSONL) for study_dir in studies}
    if methods is not None:
        present = {r["method"] for study_rows in registries.values() for r in study_rows}
        missing = [m for m in methods if m not in present]
        if missing:
            raise UserError(f"--methods: no study among the inputs has rows of {missing[0]}")
    sources: list[str] = []  # where each row came from, for the duplicate check
    for study_dir, study_rows in registries.items():
        picked = [r for r in study_rows if methods is None or r["method"] in methods]
        rows.extend(picked)
        sources.extend(f"study {study_dir}" for _ in picked)
        commands.extend(json.loads((study_dir / STUDY_FILE).read_text()).get("commands", []))
    for path in files:
        evaluation = load_evaluation(path)
        config = evaluation["config"]
        provenance = _provenance(
            git_commit=commit,
            eval_file=str(path.resolve()),
            weights_fingerprint=config.get("checkpoint_fingerprint"),
        )
        run_dir = config.get("run_dir")
        if run_dir and (Path(run_dir) / RUN_FILE).is_file():
            info = runs.read_run_info(Path(run_dir))
            record = json.loads((Path(run_dir) / RUN_FILE).read_text())
            provenance.update(
                preset=info.preset,
                steps=int(info.config.get("steps", 0)) or None,
                config_hash=_hash(info.config),
            )
            commands.extend(_run_commands(Path(run_dir), info, record))
        if config.get("calibration"):
            commands.append(str(config["calibration"]["command"]))
        commands.append(config["command"])
        row = registry_row(evaluation, config["setting"], provenance)
        if method_from_run and run_dir:
            # Runs NAME-s<seed> of one variant pool as its training seeds.
            label = Path(run_dir).name
            suffix = f"-s{config.get('training_seed')}"
            label = label[: -len(suffix)] if label.endswith(suffix) and len(label) > len(suffix) else label
            row["algorithm"], row["method"] = row["method"], label
        rows.append(row)
        sources.append(str(path))
    seen: dict[tuple[Any, Any, Any], str] = {}
    for row, source in zip(rows, sources, strict=True):
        key = (row["method"], row.get("training_seed"), row["setting"])
        if key in seen:
            raise UserError(
                f"two rows for {key[0]} seed {key[1]} {key[2]}: {seen[key]} and {source}; "
                "leave one out (--methods selects a study's rows)"
            )
        seen[key] = source
    out.mkdir(parents=True, exist_ok=True)
    write_registry(out, rows)
    write_jsonl(out / CURVES_JSONL, [])
    write_jsonl(out / CONSTRAINTS_JSONL, [])
    study = {
        "imported": True,
        "spec": {"name": name or out.name},
        "commands": [
            *dict.fromkeys(commands),
            f"fusiondrive study import {' '.join(inputs)} --out {out}"
            + (" --method-from-run" if method_from_run else "")
            + (f" --methods {','.join(methods)}" if methods is not None else ""),
        ],
    }
    from fusiondrive.fsio import write_json_atomic

    write_json_atomic(marker, study)
    return len(rows)


# ============================================================================================
# status


def study_status(out: str | Path) -> str:
    """The job table of a study directory: done / running / failed / blocked / to do, with times."""
    out = Path(out)
    study = _read_study(out)
    if study is None:
        raise UserError(
            f"{out} is not a study directory (no readable {STUDY_FILE}); start one with `study run`"
        )
    jobs = [Job.from_dict(j) for j in study["jobs"]]
    statuses = job_statuses(out, jobs)
    lines = [
        f"study {study['spec']['name']} in {out}",
        f"{'job':<52}{'status':<10}{'time':>10}  started / note",
    ]
    counts: dict[str, int] = {}
    for job in jobs:
        s = statuses[job.id]
        counts[s.status] = counts.get(s.status, 0) + 1
        state = s.state or {}
        seconds = state.get("seconds")
        when = state.get("started", "") if s.status in ("done", "running", "failed") else ""
        timing = _format_seconds(seconds) if seconds is not None and s.status in ("done", "failed") else ""
        note = f"  {s.note}" if s.note else ""
        lines.append(f"{job.id:<52}{s.status:<10}{timing:>10}  {when}{note}")
    remaining = estimate_wall_seconds(jobs, int(study["spec"].get("workers", 1)), statuses)
    lines.append(
        ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) + f"; about {_format_seconds(remaining)} "
        f"of work left at the spec's worker count"
    )
    return "\n".join(lines)


# ============================================================================================
# the demo: collect -> train FUSION -> evaluate both settings (+ the IDM expert) -> report

DEMO_ALGORITHM = "fusion"
# Trained beside FUSION so the demo shows whether it beats the strongest one-step imitator.
DEMO_BASELINE = "bc-safe"
DEMO_TRAINING_SEED = 0


@dataclass
class DemoConfig:
    """What the demo runs; ``fusiondrive demo`` uses the defaults (tests shrink them)."""

    collect_preset: str = "quick"
    collect_episodes: int | None = None  # None: the preset's
    train_preset: str = "quick"  # FUSION's preset
    baseline_preset: str = "quick"  # Safe-BC's preset
    train_steps: int | None = None  # None: the preset's
    train_overrides: dict[str, Any] = field(default_factory=dict)
    baseline_steps: int | None = None  # None: the baseline's quick preset
    # Two episodes per road per setting: every road exercised, small enough for 2 cores.
    episodes_per_road: int = 2
    eval_roads: tuple[str, ...] | None = None  # None: the dataset's roads
    expert: str = "expert:normal"


@dataclass
class DemoPaths:
    root: Path

    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def run(self) -> Path:
        return self.run_of(DEMO_ALGORITHM)

    def run_of(self, algorithm: str) -> Path:
        return self.root / "runs" / f"{algorithm}-seed{DEMO_TRAINING_SEED}"

    @property
    def evals(self) -> Path:
        return self.root / "evals"

    @property
    def report(self) -> Path:
        return self.root / "report"


def _stage(name: str) -> float:
    print(f"== {name}", flush=True)
    return time.perf_counter()


def _done(name: str, started: float, note: str = "") -> None:
    print(f"   {name}: {time.perf_counter() - started:.0f} s{note}", flush=True)


def _finished_evaluation(path: Path) -> bool:
    from fusiondrive.eval.evaluate import SCHEMA_VERSION, load_evaluation

    if not path.is_file():
        return False
    try:
        return load_evaluation(path)["schema_version"] == SCHEMA_VERSION
    except UserError:
        return False


def run_demo(out: str | Path = "demo", workers: int = 2, config: DemoConfig | None = None) -> Path:
    """Run (or finish) every stage of the demo; returns the report's ``index.md``.

    Each stage leaves its output under ``out`` and is skipped when rerun if that output is
    complete, so an interrupted demo continues where it stopped.
    """
    from fusiondrive.algos.trainer import train
    from fusiondrive.data import OfflineDataset
    from fusiondrive.data.collect import build_spec, collect
    from fusiondrive.eval.evaluate import evaluate
    from fusiondrive.eval.report import build_report
    from fusiondrive.executor import ExecutorConfig

    if workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers}")
    config = config or DemoConfig()
    paths = DemoPaths(Path(out))
    paths.root.mkdir(parents=True, exist_ok=True)
    total = time.perf_counter()

    started = _stage(f"collect ({config.collect_preset} preset) -> {paths.data}")
    result = collect(
        build_spec(config.collect_preset, episodes=config.collect_episodes),
        paths.data,
        executor=ExecutorConfig(workers=workers),
        created_by=f"fusiondrive demo --out {paths.root} --workers {workers}",
    )
    _done("collect", started, " (already complete)" if result.units_run == 0 else "")

    for algorithm, preset, steps, overrides in (
        (DEMO_ALGORITHM, config.train_preset, config.train_steps, config.train_overrides),
        (DEMO_BASELINE, config.baseline_preset, config.baseline_steps, {}),
    ):
        run_dir = paths.run_of(algorithm)
        started = _stage(f"train {algorithm} ({preset} preset) -> {run_dir}")
        if (run_dir / CHECKPOINT_DIR / FINAL_CHECKPOINT).is_file():
            _done("train", started, " (already trained)")
            continue
        resume = (run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT).is_file()
        train(
            algorithm,
            paths.data,
            run_dir,
            preset=preset,
            steps=steps,
            seed=DEMO_TRAINING_SEED,
            device="cpu",
            resume=resume,
            overrides=None if resume else dict(overrides),
        )
        _done("train", started, " (resumed)" if resume else "")

    dataset = OfflineDataset(paths.data)
    roads = config.eval_roads or tuple(dataset.env_config.roads)
    episodes = config.episodes_per_road * len(roads)
    start_seed = EVAL_SEED_START  # above every collected seed; the same for every evaluation
    baseline = str(paths.run_of(DEMO_BASELINE))
    evaluations = [
        (str(paths.run), "policy-mismatch", paths.evals / "fusion_policy-mismatch.json", True),
        (str(paths.run), "dynamics-mismatch", paths.evals / "fusion_dynamics-mismatch.json", False),
        (baseline, "policy-mismatch", paths.evals / f"{DEMO_BASELINE}_policy-mismatch.json", False),
        (baseline, "dynamics-mismatch", paths.evals / f"{DEMO_BASELINE}_dynamics-mismatch.json", False),
        (config.expert, "policy-mismatch", paths.evals / "expert_policy-mismatch.json", False),
        (config.expert, "dynamics-mismatch", paths.evals / "expert_dynamics-mismatch.json", False),
    ]
    for target, setting, eval_out, record_frames in evaluations:
        started = _stage(f"evaluate {target} ({setting}, {episodes} episodes) -> {eval_out}")
        if _finished_evaluation(eval_out):
            _done("evaluate", started, " (already done)")
            continue
        evaluate(
            target,
            setting,
            episodes,
            start_seed,
            roads=config.eval_roads,
            workers=workers,
            out=eval_out,
            data=str(paths.data) if target.startswith("expert:") else None,
            record_frames=record_frames,
        )
        _done("evaluate", started)

    started = _stage(f"report -> {paths.report}")
    index = build_report([str(paths.run), str(paths.evals)], paths.report)
    _done("report", started)
    print(demo_verdict(paths), flush=True)
    print(f"demo finished in {time.perf_counter() - total:.0f} s; the report is at {index}", flush=True)
    return index


def demo_verdict(paths: DemoPaths) -> str:
    """One line: FUSION's success and cost against Safe-BC's in both settings, and what to do
    if FUSION trails (the demo's budget is small; the cpu-ensemble preset on 720 episodes is the
    one that beats Safe-BC and the experts, docs/results_fusion_cpu_ensemble_quick.md)."""
    from fusiondrive.eval.evaluate import load_evaluation

    def overall(name: str, setting: str) -> dict[str, Any]:
        return load_evaluation(paths.evals / f"{name}_{setting}.json")["aggregates"]["overall"]

    parts, trails = [], False
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        ours, theirs = overall("fusion", setting), overall(DEMO_BASELINE, setting)
        ours_success, their_success = ours["success_rate"]["mean"], theirs["success_rate"]["mean"]
        trails |= ours_success < their_success
        parts.append(
            f"{setting} success {ours_success:.2f} (cost {ours['cost']['mean']:.2f}) vs "
            f"{their_success:.2f} (cost {theirs['cost']['mean']:.2f})"
        )
    line = f"FUSION vs {DEMO_BASELINE}: " + "; ".join(parts)
    if trails:
        line += (
            f" -- FUSION trails {DEMO_BASELINE} on the demo's 180 episodes; it leads only with 720 "
            "(collect --episodes 720, train --preset cpu-ensemble, calibrate: "
            "docs/results_fusion_cpu_ensemble_quick.md, docs/fusion.md)"
        )
    return line


# ============================================================================================
# commands


def register(app: Any) -> None:
    """Add ``study run``, ``study status`` and ``demo`` to the root app."""
    study_app = typer.Typer(
        help="Studies: every method x seed x setting, resumable, into a results registry.",
        no_args_is_help=True,
    )
    app.add_typer(study_app, name="study")

    @study_app.command("run")
    def study_run_command(
        spec: Annotated[
            str, typer.Argument(help=f"A built-in spec ({', '.join(BUILTIN_SPECS)}) or a YAML file.")
        ],
        out: Annotated[
            Path, typer.Option(help="Study directory (jobs, runs, evaluations, registry, report).")
        ],
        workers: Annotated[int | None, typer.Option(help="Jobs run at once (default: the spec's).")] = None,
        backend: Annotated[str, typer.Option(help="local (processes) or ray.")] = "local",
        address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray).")] = None,
        threads: Annotated[int, typer.Option(help="Torch threads per training job.")] = 1,
        device: Annotated[str, typer.Option(help="Training device: cpu, cuda or auto.")] = "cpu",
        dry_run: Annotated[
            bool, typer.Option(help="Print the plan and a time estimate; run nothing.")
        ] = False,
        train_gpus: Annotated[
            float | None,
            typer.Option(
                help="GPUs per training job on Ray (it trains on cuda); default: 1 if the cluster has a GPU."
            ),
        ] = None,
        methods: Annotated[
            str | None,
            typer.Option(
                help="Comma-separated: run only these methods' jobs; the registry keeps the others' rows."
            ),
        ] = None,
    ) -> None:
        """Run (or resume) a study: collect -> train every (method, seed) -> evaluate -> report."""
        chosen = _methods_option(methods, "name at least one of the study's methods")
        result = run_study(
            spec,
            out,
            workers=workers,
            backend=backend,
            address=address,
            threads=threads,
            device=device,
            dry_run=dry_run,
            train_gpus=train_gpus,
            methods=chosen,
        )
        if result is not None and result.exit_code:
            raise typer.Exit(result.exit_code)

    @study_app.command("import")
    def study_import_command(
        inputs: Annotated[
            list[str],
            typer.Argument(help="Evaluation JSON files, directories of them, or study directories."),
        ],
        out: Annotated[Path, typer.Option(help="Registry directory to write (new, or a previous import).")],
        name: Annotated[
            str | None, typer.Option(help="Name shown in the report (default: --out's name).")
        ] = None,
        method_from_run: Annotated[
            bool, typer.Option(help="Name each run's rows after its directory, not its algorithm.")
        ] = False,
        methods: Annotated[
            str | None,
            typer.Option(help="Comma-separated: keep only these methods' rows of the study directories."),
        ] = None,
    ) -> None:
        """A results registry from evaluations run by hand; then `fusiondrive report DIR`."""
        chosen = _methods_option(methods, "name at least one method")
        count = import_evaluations(inputs, out, name, method_from_run, chosen)
        print(f"imported {count} evaluations into {out}; build the tables with `fusiondrive report {out}`")

    @study_app.command("status")
    def study_status_command(
        out: Annotated[Path, typer.Argument(help="A study directory.")],
    ) -> None:
        """The job table of a study: done / running / failed / blocked / to do, with times."""
        print(study_status(out))

    @app.command("demo")
    def demo_command(
        out: Annotated[Path, typer.Option(help="Directory for every stage's output.")] = Path("demo"),
        workers: Annotated[int, typer.Option(help="Simulator processes for collection and evaluation.")] = 2,
    ) -> None:
        """The whole quick pipeline: collect -> train FUSION and Safe-BC -> evaluate both settings
        beside the IDM expert -> report."""
        run_demo(out, workers=workers)


__all__ = [
    "BUILTIN_SPECS",
    "DemoConfig",
    "DemoPaths",
    "StudySpec",
    "load_spec",
    "make_plan",
    "run_demo",
    "run_study",
    "study_status",
]
