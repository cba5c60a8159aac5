"""A study spec: read from a built-in name or a YAML file, checked, and resolved (docs/study.md).

``parse_spec`` reads the spec one section at a time (dataset, methods, seeds, training
budgets, evaluation, checkpoint curves, calibration, shifts), each step checking its own keys
and returning the ``StudySpec`` fields it resolves; a mistake anywhere is a one-line
``UserError`` naming the spec and the key, raised before any job runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from fusiondrive.errors import UserError
from fusiondrive.eval.registry import PAPER_SETTINGS, STUDY_SETTINGS
from fusiondrive.spec import EVAL_SEED_START, HIGH_DATA_SEED_START, VALIDATION_SEED_START

SPEC_DIR = Path(__file__).resolve().parents[1] / "configs" / "study"
BUILTIN_SPECS = ("smoke", "quick", "standard", "paper")
TEST_SEED_START = EVAL_SEED_START  # above every data seed
DEFAULT_EXPERTS = ("expert:cautious", "expert:normal")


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
    # Methods also evaluated as one ensemble of all their training seeds' runs (the same help for
    # every method: fusiondrive.policy.EnsemblePolicy), once per rule in ensemble_actions.
    ensemble_methods: tuple[str, ...]
    ensemble_actions: tuple[str, ...]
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
    "ensembles",
    "shift",
    "workers",
}


def spec_error(source: str, message: str) -> UserError:
    return UserError(f"study spec {source}: {message}")


def _is_real(value: Any) -> bool:
    """A finite number as a spec may write it (YAML booleans are not numbers)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _count(source: str, what: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise spec_error(source, f"{what} must be an integer >= {minimum}, got {value!r}")
    return value


def _mapping(source: str, what: str, value: Any, keys: set[str]) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise spec_error(source, f"{what} must be a mapping, got {value!r}")
    unknown = sorted(set(value) - keys)
    if unknown:
        raise spec_error(source, f"unknown key(s) {unknown} in {what}; known: {', '.join(sorted(keys))}")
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
    """The spec's sections, each read and checked by its own step, in this order."""
    from fusiondrive.algos.registry import list_algorithms

    _mapping(source, "the spec", data, _TOP_KEYS)
    algorithms = list_algorithms()
    dataset = _parse_dataset(source, data.get("dataset"))
    learned, experts = _parse_methods(source, data, algorithms)
    seeds = _parse_seeds(source, data.get("seeds", [0]))
    train = _mapping(source, "train", data.get("train"), {"preset", "steps", "overrides", "methods"})
    preset = train.get("preset", "quick")
    budgets = _resolve_budgets(source, learned, preset, train, algorithms)
    evaluation = _parse_evaluation(source, data.get("evaluate"))
    curves = _parse_curves(source, data.get("curves"), learned, seeds)
    calibration = _parse_calibration(source, data.get("calibrate"), learned, budgets)
    ensembles = _parse_ensembles(source, data.get("ensembles"), learned, seeds)
    shift = _parse_shift(source, data.get("shift"), dataset, evaluation["settings"])
    workers = _count(source, "workers", data.get("workers", 2))
    _check_seed_ranges(
        source,
        evaluation["start_seed"],
        evaluation["episodes"],
        {
            "curves": (
                curves["curve_start_seed"],
                curves["curve_episodes"] if curves["curve_methods"] else 0,
            ),
            "calibrate": (
                calibration["calibrate_start_seed"],
                calibration["calibrate_episodes"] if calibration["calibrate_methods"] else 0,
            ),
        },
    )
    return StudySpec(
        name=str(data.get("name") or Path(source).stem),
        description=str(data.get("description", "")),
        dataset=dataset,
        methods=tuple(learned),
        experts=tuple(experts),
        seeds=tuple(int(s) for s in seeds),
        train_preset=preset,
        budgets=budgets,
        **evaluation,
        **curves,
        **calibration,
        **ensembles,
        **shift,
        workers=workers,
        source=source,
        raw=data,
    )


def _parse_dataset(source: str, raw: Any) -> dict[str, Any]:
    dataset = dict(_mapping(source, "dataset", raw, {"preset", "episodes", "seed", "path"}))
    if "path" in dataset:
        if set(dataset) != {"path"}:
            raise spec_error(source, "dataset: give either path or preset/episodes/seed, not both")
        return dataset
    from fusiondrive.data.collect import PRESETS as COLLECT_PRESETS

    dataset.setdefault("preset", "quick")
    if dataset["preset"] not in COLLECT_PRESETS:
        raise spec_error(
            source, f"unknown collect preset {dataset['preset']!r}; choose {', '.join(COLLECT_PRESETS)}"
        )
    if dataset.get("episodes") is not None:
        _count(source, "dataset.episodes", dataset["episodes"])
    if dataset.get("seed") is not None:
        _count(source, "dataset.seed", dataset["seed"], 0)
    return dataset


def _parse_methods(
    source: str, data: dict[str, Any], algorithms: dict[str, Any]
) -> tuple[list[str], list[str]]:
    """``methods`` minus ``exclude`` -> (learned methods, experts), each in the spec's order."""
    from fusiondrive.envs import DRIVER_LEVELS

    raw_methods = data.get("methods", "all")
    experts = data.get("experts", list(DEFAULT_EXPERTS))
    if not isinstance(experts, list):
        raise spec_error(source, f"experts must be a list of expert:<level>, got {experts!r}")
    if raw_methods == "all":
        names = list(algorithms) + list(experts)
    elif isinstance(raw_methods, list) and raw_methods:
        # A list names its experts itself; an experts key beside it adds them (it used to be
        # dropped without a word, so a spec asking for experts ran none).
        names = [str(m) for m in raw_methods] + (list(experts) if "experts" in data else [])
    else:
        raise spec_error(source, f"methods must be 'all' or a non-empty list, got {raw_methods!r}")
    exclude = data.get("exclude") or []
    names = [m for m in names if m not in exclude]
    learned, expert_names = [], []
    for method in dict.fromkeys(names):
        if method.startswith("expert:"):
            level = method.split(":", 1)[1]
            if level not in DRIVER_LEVELS:
                raise spec_error(source, f"unknown expert {method!r}; use expert:<{'|'.join(DRIVER_LEVELS)}>")
            expert_names.append(method)
        elif method in algorithms:
            learned.append(method)
        else:
            raise spec_error(
                source, f"unknown method {method!r}; known: {', '.join(algorithms)}, expert:<level>"
            )
    if not learned and not expert_names:
        raise spec_error(source, "no methods left to run")
    return learned, expert_names


def _parse_seeds(source: str, seeds: Any) -> list[int]:
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = list(range(_count(source, "seeds", seeds)))
    if not isinstance(seeds, list) or not seeds:
        raise spec_error(
            source, f"seeds must be a count or a non-empty list of training seeds, got {seeds!r}"
        )
    for seed in seeds:
        _count(source, "each training seed", seed, 0)
    if len(set(seeds)) != len(seeds):
        raise spec_error(source, f"training seeds {seeds} repeat a seed; each seed must appear once")
    return seeds


def _parse_evaluation(source: str, raw: Any) -> dict[str, Any]:
    evaluate = _mapping(source, "evaluate", raw, {"settings", "episodes", "start_seed"})
    settings = evaluate.get("settings", list(PAPER_SETTINGS))
    if settings == "all":
        settings = list(STUDY_SETTINGS)
    if not isinstance(settings, list) or not settings:
        raise spec_error(source, f"evaluate.settings must be a non-empty list or 'all', got {settings!r}")
    for setting in settings:
        if setting not in STUDY_SETTINGS:
            raise spec_error(source, f"unknown setting {setting!r}; choose from {', '.join(STUDY_SETTINGS)}")
    return {
        "settings": tuple(dict.fromkeys(settings)),
        "episodes": _count(source, "evaluate.episodes", evaluate.get("episodes", 60)),
        "start_seed": _count(source, "evaluate.start_seed", evaluate.get("start_seed", TEST_SEED_START), 0),
    }


def _parse_curves(source: str, raw: Any, learned: list[str], seeds: list[int]) -> dict[str, Any]:
    """Checkpoint curves on validation seeds: which runs, how many checkpoints, which seeds."""
    curves = _mapping(source, "curves", raw, {"methods", "seeds", "checkpoints", "episodes", "start_seed"})
    checkpoints = _count(source, "curves.checkpoints", curves.get("checkpoints", 0), 0)
    curve_methods = curves.get("methods", "all")
    curve_methods = learned if curve_methods == "all" else list(curve_methods or [])
    for method in curve_methods:
        if method not in learned:
            raise spec_error(
                source, f"curves.methods names {method!r}, which is not a learned method of this study"
            )
    curve_seeds = curves.get("seeds", "all")
    curve_seeds = list(seeds) if curve_seeds == "all" else curve_seeds
    if not isinstance(curve_seeds, list) or not curve_seeds or any(s not in seeds for s in curve_seeds):
        raise spec_error(
            source, f"curves.seeds must be 'all' or a non-empty list of the training seeds {seeds}"
        )
    if checkpoints == 0:
        curve_methods = []
    return {
        "curve_methods": tuple(curve_methods),
        "curve_seeds": tuple(int(s) for s in curve_seeds),
        "curve_checkpoints": checkpoints,
        "curve_episodes": _count(source, "curves.episodes", curves.get("episodes", 6)),
        "curve_start_seed": _count(
            source, "curves.start_seed", curves.get("start_seed", VALIDATION_SEED_START), 0
        ),
    }


def _parse_ensembles(source: str, raw: Any, learned: list[str], seeds: list[int]) -> dict[str, Any]:
    """Which methods are also evaluated as an ensemble of their training seeds' runs, and how."""
    from fusiondrive.policy import DEFAULT_ENSEMBLE_ACTION, ENSEMBLE_ACTIONS

    ensembles = _mapping(source, "ensembles", raw, {"methods", "action"})
    methods = ensembles.get("methods", [])
    methods = list(learned) if methods == "all" else list(methods or [])
    for method in methods:
        if method not in learned:
            raise spec_error(
                source, f"ensembles.methods names {method!r}, which is not a learned method of this study"
            )
    if methods and len(seeds) < 2:
        raise spec_error(source, f"an ensemble of a method's training seeds needs >= 2 seeds, got {seeds}")
    # One rule, or a list: each listed method is then evaluated once per rule (one registry
    # method per rule, fusiondrive.eval.tables.ensemble_method), so rules are compared on the
    # same runs and seeds instead of one being picked for a method.
    action = ensembles.get("action", DEFAULT_ENSEMBLE_ACTION)
    actions = list(action) if isinstance(action, list) else [action]
    choices = ", ".join(ENSEMBLE_ACTIONS)
    if not actions:
        raise spec_error(source, f"ensembles.action must name at least one rule of {choices}")
    for rule in actions:
        if rule not in ENSEMBLE_ACTIONS:
            raise spec_error(
                source, f"ensembles.action must be one of {choices} (or a list of them), got {rule!r}"
            )
    if len(set(actions)) < len(actions):
        raise spec_error(source, f"ensembles.action names a rule twice: {actions}")
    return {"ensemble_methods": tuple(methods), "ensemble_actions": tuple(actions)}


def _parse_calibration(
    source: str, raw: Any, learned: list[str], budgets: dict[str, MethodBudget]
) -> dict[str, Any]:
    """Calibration of C0 on validation seeds (fusiondrive calibrate), before evaluation."""
    calibrate = _mapping(source, "calibrate", raw, {"methods", "budgets", "episodes", "start_seed"})
    conditioned = [m for m in learned if budgets[m].budget_conditioned]
    methods = calibrate.get("methods", [])
    methods = conditioned if methods == "all" else list(methods or [])
    for method in methods:
        if method not in conditioned:
            raise spec_error(
                source,
                f"calibrate.methods names {method!r}, which is not a budget-conditioned learned method of "
                f"this study ({', '.join(conditioned) or 'none'})",
            )
    candidates = calibrate.get("budgets", [0, 0.5, 1])
    if (
        not isinstance(candidates, list)
        or len(candidates) < 2
        or any(not _is_real(b) or b < 0 for b in candidates)
    ):
        raise spec_error(
            source, f"calibrate.budgets must list at least two budgets >= 0, got {candidates!r}"
        )
    episodes = _count(source, "calibrate.episodes", calibrate.get("episodes", 20))
    start = _count(source, "calibrate.start_seed", calibrate.get("start_seed", VALIDATION_SEED_START), 0)
    if methods and start < VALIDATION_SEED_START:
        raise spec_error(
            source,
            f"calibrate.start_seed {start} is below the validation range "
            f"(>= {VALIDATION_SEED_START}); no test scenario may choose C0",
        )
    return {
        "calibrate_methods": tuple(methods),
        "calibrate_budgets": tuple(float(b) for b in candidates),
        "calibrate_episodes": episodes,
        "calibrate_start_seed": start,
    }


def _parse_shift(
    source: str, raw: Any, dataset: dict[str, Any], settings: tuple[str, ...]
) -> dict[str, Any]:
    """The held-out shifts: the roads road-shift trains on, the level style-shift drops, stress."""
    from fusiondrive.envs import DRIVER_LEVELS
    from fusiondrive.envs.config import ROADS

    shift = _mapping(source, "shift", raw, {"train_roads", "drop_level", "stress_density_factor", "episodes"})
    train_roads = tuple(shift.get("train_roads", ["straight", "curve", "ramp", "intersection"]))
    unknown_roads = [r for r in train_roads if r not in ROADS]
    if unknown_roads or not train_roads:
        raise spec_error(
            source, f"shift.train_roads {list(train_roads)} must be a non-empty subset of {', '.join(ROADS)}"
        )
    drop_level = str(shift.get("drop_level", "cautious"))
    if drop_level not in DRIVER_LEVELS:
        raise spec_error(
            source, f"shift.drop_level {drop_level!r} is not a driver level ({', '.join(DRIVER_LEVELS)})"
        )
    factor = shift.get("stress_density_factor", 2.0)
    if not _is_real(factor) or factor <= 0:
        raise spec_error(source, f"shift.stress_density_factor must be a positive number, got {factor!r}")
    shift_episodes = shift.get("episodes")
    if shift_episodes is not None:
        _count(source, "shift.episodes", shift_episodes)
    if "path" in dataset and {"road-shift", "style-shift"} & set(settings):
        raise spec_error(
            source, "road-shift and style-shift collect their own datasets: give dataset.preset, not a path"
        )
    return {
        "train_roads": train_roads,
        "drop_level": drop_level,
        "stress_density_factor": float(factor),
        "shift_episodes": shift_episodes,
    }


def _check_seed_ranges(
    source: str, start: int, episodes: int, validation: dict[str, tuple[int, int]]
) -> None:
    """Test seeds sit between the two blocks of data seeds (below ``TEST_SEED_START``, and from
    ``HIGH_DATA_SEED_START`` up), and no validation range (``{section: (start, episodes)}``, 0
    episodes = unused) overlaps them or the data seeds."""
    test = range(start, start + episodes)
    if start < TEST_SEED_START:
        raise spec_error(
            source,
            f"evaluate.start_seed {start} overlaps the data seeds (< {TEST_SEED_START}); test seeds start at "
            f"{TEST_SEED_START}",
        )
    if test.stop > HIGH_DATA_SEED_START:
        raise spec_error(
            source,
            f"evaluate seeds {start}..{test.stop - 1} reach the data seeds of collection seeds 10 and up "
            f"(>= {HIGH_DATA_SEED_START}); start the test seeds lower",
        )
    for section, (vstart, vepisodes) in validation.items():
        if not vepisodes:
            continue
        seeds = range(vstart, vstart + vepisodes)
        if vstart < TEST_SEED_START or seeds.stop > HIGH_DATA_SEED_START:
            raise spec_error(
                source,
                f"{section} seeds {vstart}..{seeds.stop - 1} overlap the data seeds (< {TEST_SEED_START} "
                f"or >= {HIGH_DATA_SEED_START})",
            )
        if seeds.start < test.stop and test.start < seeds.stop:
            raise spec_error(
                source,
                f"{section} seeds {vstart}..{seeds.stop - 1} overlap the test seeds "
                f"{start}..{test.stop - 1}; "
                f"move evaluate.start_seed or {section}.start_seed (validation seeds start at "
                f"{VALIDATION_SEED_START})",
            )


def _resolve_budgets(
    source: str, learned: list[str], preset: str, train: dict[str, Any], algorithms: dict[str, Any]
) -> dict[str, MethodBudget]:
    """Each learned method's training budget: the study's preset, steps and overrides, then its own."""
    from fusiondrive.algos.presets import PRESETS

    if preset not in PRESETS:
        raise spec_error(source, f"unknown train.preset {preset!r}; choose {', '.join(PRESETS)}")
    global_steps = train.get("steps")
    if global_steps is not None:
        _count(source, "train.steps", global_steps)
    per_method = train.get("methods") or {}
    if not isinstance(per_method, dict):
        raise spec_error(source, "train.methods must map method names to {preset, steps, overrides}")
    for method in per_method:
        if method not in algorithms:
            raise spec_error(source, f"train.methods names unknown method {method!r}")
    return {
        method: _method_budget(
            source, method, algorithms[method], preset, global_steps, train.get("overrides") or {}, per_method
        )
        for method in learned
    }


def _method_budget(
    source: str,
    method: str,
    entry: Any,
    preset: str,
    global_steps: int | None,
    global_overrides: dict[str, Any],
    per_method: dict[str, Any],
) -> MethodBudget:
    from fusiondrive.algos.presets import build_config, config_to_dict, preset_names

    own = _mapping(
        source, f"train.methods.{method}", per_method.get(method), {"preset", "steps", "overrides"}
    )
    method_preset = own.get("preset", preset)
    if method_preset not in preset_names(entry):
        raise spec_error(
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
    except (UserError, TypeError, ValueError) as err:
        raise spec_error(source, f"training config of {method}: {err}") from err
    defaults = {f.name: f.default for f in dataclasses.fields(entry.cls.config_cls)}
    hashed = {k: v for k, v in config.items() if not (k in entry.cls.added_fields and v == defaults[k])}
    digest = hashlib.sha256(
        json.dumps({"method": method, "config": hashed}, sort_keys=True, default=str).encode()
    ).hexdigest()[:16]
    return MethodBudget(
        method_preset,
        int(config["steps"]),
        overrides,
        config,
        digest,
        entry.sampler_kind,
        entry.cls.budget_conditioned(built),
    )
