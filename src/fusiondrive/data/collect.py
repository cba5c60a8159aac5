"""The collector: IDM drivers of mixed quality drive ``SafeDriveEnv``; episodes become shards.

Episode ``i`` of a collection is fully determined by (collection seed, i): its scenario seed
(``scenario_seed``: ``seed * SEED_BLOCK + i`` for seeds 0-9, below the evaluation seeds; for
seeds 10-99 a block from ``HIGH_DATA_SEED_START`` up, above every evaluation range), its road
(``roads[i % len(roads)]``, so roads get equal shares), its driver level (drawn from the
preset's mixture) and the driver's sampled parameters, all from
``numpy.random.default_rng([seed, i])``. Episodes are grouped into work units of a few
episodes; a worker process (one simulator each) runs a unit and writes it as its own shard
atomically. A killed run re-run with the same command finds the finished shards, runs only
the missing units and writes the manifest last, so no episode is lost, duplicated or torn.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fusiondrive import locks
from fusiondrive.data import schema
from fusiondrive.data.recorder import EpisodeRecorder
from fusiondrive.data.storage import (
    EpisodeRecord,
    file_sha256,
    open_shard,
    read_manifest,
    remove_stale_temp_files,
    shard_metadata,
    write_json_atomic,
    write_manifest,
    write_shard,
)
from fusiondrive.errors import Interrupted, UserError
from fusiondrive.executor import ExecutorConfig, run_tasks
from fusiondrive.fsio import write_errors
from fusiondrive.spec import EVAL_SEED_START, HIGH_DATA_SEED_START

log = logging.getLogger(__name__)

PRESETS = ("smoke", "quick", "paper")
# Data scenario seeds are seed * SEED_BLOCK + i for collection seeds 0..LOW_COLLECTION_SEEDS - 1,
# every one below EVAL_SEED_START, where evaluation draws its scenario seeds from. Ten datasets
# are not enough for fresh replications, and there is no room left below EVAL_SEED_START, so seeds
# from LOW_COLLECTION_SEEDS up take blocks from HIGH_DATA_SEED_START, above every evaluation range
# (seeds 0-9 keep their old scenarios, so their datasets are collected as before).
SEED_BLOCK = 100_000
LOW_COLLECTION_SEEDS = 10
MAX_COLLECTION_SEED = 99
MAX_EPISODES = SEED_BLOCK


def scenario_seed(seed: int, index: int) -> int:
    """The scenario seed of episode ``index`` of collection seed ``seed``."""
    if seed < LOW_COLLECTION_SEEDS:
        return seed * SEED_BLOCK + index
    return HIGH_DATA_SEED_START + (seed - LOW_COLLECTION_SEEDS) * SEED_BLOCK + index


def scenario_seed_rule(seed: int) -> str:
    """``scenario_seed`` in words, as a dataset manifest records it."""
    if seed < LOW_COLLECTION_SEEDS:
        return f"seed * {SEED_BLOCK} + episode index"
    return f"{HIGH_DATA_SEED_START} + (seed - {LOW_COLLECTION_SEEDS}) * {SEED_BLOCK} + episode index"


@dataclass(frozen=True)
class CollectionSpec:
    """Everything that defines a dataset's content (worker count is not part of it)."""

    preset: str
    episodes: int
    seed: int
    episodes_per_unit: int
    env_config: dict[str, Any]
    level_mixture: dict[str, float]

    def dataset_id(self) -> str:
        canonical = json.dumps(dataclasses.asdict(self), sort_keys=True)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]

    @property
    def num_units(self) -> int:
        return -(-self.episodes // self.episodes_per_unit)

    def unit_episodes(self, unit: int) -> range:
        first = unit * self.episodes_per_unit
        return range(first, min(first + self.episodes_per_unit, self.episodes))


@dataclass(frozen=True)
class EpisodePlan:
    index: int
    scenario_seed: int
    road: str
    driver: dict[str, Any]  # DriverSpec.to_dict()
    driver_seed: int


def plan_episode(spec: CollectionSpec, index: int) -> EpisodePlan:
    """The scenario and driver of episode ``index``: a pure function of (spec, index)."""
    from fusiondrive.envs import sample_driver

    rng = np.random.default_rng([spec.seed, index])
    levels = sorted(spec.level_mixture)
    weights = np.array([spec.level_mixture[level] for level in levels], dtype=np.float64)
    level = levels[int(rng.choice(len(levels), p=weights / weights.sum()))]
    driver = sample_driver(level, rng)
    roads = spec.env_config["roads"]
    return EpisodePlan(
        index=index,
        scenario_seed=scenario_seed(spec.seed, index),
        road=roads[index % len(roads)],
        driver=driver.to_dict(),
        driver_seed=int(rng.integers(0, 2**31 - 1)),
    )


# ------------------------------------------------------------------------------------------
# presets and argument checking


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    episodes: int
    episodes_per_unit: int
    seed: int
    bev: bool
    workers: int
    env: dict[str, Any] = field(default_factory=dict)
    level_mixture: dict[str, float] = field(default_factory=dict)
    leader: bool = False  # record the lane's leader vector (fusiondrive.spec); off keeps old datasets' schema


def load_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise UserError(f"unknown collect preset {name!r}; choose one of {', '.join(PRESETS)}")
    text = (resources.files("fusiondrive") / "configs" / "collect" / f"{name}.yaml").read_text()
    data = yaml.safe_load(text)
    return Preset(name=name, **data)


def build_spec(
    preset: str,
    *,
    episodes: int | None = None,
    roads: list[str] | None = None,
    density: float | None = None,
    traffic_style: str | None = None,
    seed: int | None = None,
    bev: bool | None = None,
    levels: list[str] | None = None,
    leader: bool | None = None,
) -> CollectionSpec:
    """Preset + command-line overrides -> a checked ``CollectionSpec`` (UserError on bad values)."""
    from fusiondrive.envs import DRIVER_LEVELS, EnvConfig

    base = load_preset(preset)
    episodes = base.episodes if episodes is None else episodes
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= MAX_EPISODES:
        raise UserError(f"--episodes must be an integer in [1, {MAX_EPISODES}], got {episodes!r}")
    seed = base.seed if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_COLLECTION_SEED:
        raise UserError(
            f"--seed must be an integer in [0, {MAX_COLLECTION_SEED}], got {seed!r} (each seed owns a block "
            f"of {SEED_BLOCK} scenario seeds outside the evaluation ranges)"
        )
    env = dict(base.env)
    if roads is not None:
        env["roads"] = [r.strip() for r in roads if r.strip()]
        if not env["roads"]:
            raise UserError("--roads is empty; give comma-separated road names, e.g. --roads straight,curve")
    if density is not None:
        env["traffic_density"] = density
    if traffic_style is not None:
        env["traffic_style"] = traffic_style
    use_bev = base.bev if bev is None else bev
    use_leader = base.leader if leader is None else leader
    env["modalities"] = ["state", "lidar"] + ["leader"] * use_leader + ["bev"] * use_bev
    env_config = EnvConfig.from_dict(env)  # validates roads, density, horizon, ...
    mixture = dict(base.level_mixture)
    if levels is not None:
        unknown = [level for level in levels if level not in DRIVER_LEVELS]
        if unknown or not levels:
            raise UserError(
                f"unknown driver level(s) {unknown or levels}; valid levels: {', '.join(DRIVER_LEVELS)}"
            )
        mixture = {level: 1.0 for level in dict.fromkeys(levels)}  # an explicit list: equal shares
    for level, weight in mixture.items():
        if level not in DRIVER_LEVELS:
            raise UserError(
                f"preset {preset!r} names unknown driver level {level!r}; valid: {', '.join(DRIVER_LEVELS)}"
            )
        if not weight > 0:
            raise UserError(f"driver level weight of {level!r} must be > 0, got {weight!r}")
    return CollectionSpec(
        preset=preset,
        episodes=episodes,
        seed=seed,
        episodes_per_unit=base.episodes_per_unit,
        env_config=env_config.to_dict(),
        level_mixture=mixture,
    )


# ------------------------------------------------------------------------------------------
# worker side


@dataclass(frozen=True)
class UnitTask:
    unit: int
    shard_path: str
    dataset_id: str
    plans: tuple[EpisodePlan, ...]


def drive_episode(env: Any, plan: EpisodePlan) -> EpisodeRecord:
    """Run one planned episode in ``env`` and keep every step."""
    from fusiondrive.envs import DriverSpec, IDMDriver

    driver = IDMDriver(DriverSpec.from_dict(plan.driver), plan.driver_seed)
    obs, _ = env.reset(seed=plan.scenario_seed, options={"road": plan.road})
    driver.reset(env)
    recorder = EpisodeRecorder(obs)
    while True:
        action = driver.act(env)
        if recorder.step(action, *env.step(action)):
            break
    return recorder.finish(
        {
            "index": plan.index,
            "seeds": plan.scenario_seed,
            "driver_seeds": plan.driver_seed,
            "roads": plan.road,
            "levels": plan.driver["level"],
            "sources": schema.SOURCE_IDM,
            "drivers": plan.driver["level"],
            **{name: plan.driver[name] for name in schema.DRIVER_PARAM_FIELDS},
        }
    )


def _run_unit(env: Any, task: UnitTask) -> dict[str, Any]:
    started = time.perf_counter()
    episodes = [drive_episode(env, plan) for plan in task.plans]
    # A full disk is one line (WriteFailure), not pages of HDF5 traceback; the shard is atomic.
    with write_errors(task.shard_path):
        write_shard(
            Path(task.shard_path),
            episodes,
            {
                "unit": task.unit,
                "dataset_id": task.dataset_id,
                "episode_indices": [p.index for p in task.plans],
            },
        )
    return {
        "unit": task.unit,
        "episodes": len(episodes),
        "steps": sum(ep.length for ep in episodes),
        "seconds": time.perf_counter() - started,
    }


# ------------------------------------------------------------------------------------------
# parent side


def claim_directory(out: Path, dataset_id: str, spec_record: dict[str, Any]) -> None:
    """Make ``out`` this dataset's directory, or check it already is (same ``dataset_id`` in its
    collection.json); refuse a file, a directory of something else, or another dataset's.
    ``spec_record`` is what collection.json keeps besides the id (``collect`` and ``drive`` share this)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; give a directory path for the dataset")
    spec_path = out / schema.COLLECTION_SPEC_NAME
    if out.is_dir() and any(out.iterdir()):
        if not spec_path.is_file():
            raise UserError(
                f"--out {out} is not empty and holds no fusiondrive collection; choose a new directory"
            )
        try:
            existing = json.loads(spec_path.read_text())
        except ValueError as err:
            raise UserError(f"{spec_path} is damaged ({err}); choose a new directory") from err
        if existing.get("dataset_id") != dataset_id:
            other = existing.get("spec", {})
            what = "human driving, " if other.get("source") == schema.SOURCE_HUMAN else ""
            count = f"{other.get('episodes')} episodes, " if "episodes" in other else ""
            raise UserError(
                f"--out {out} holds a different dataset ({what}preset {other.get('preset')!r}, "
                f"{count}seed {other.get('seed')}); "
                "re-run with the same arguments to resume it, or choose a new directory"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(spec_path, {"dataset_id": dataset_id, "spec": spec_record})


def _prepare_directory(out: Path, spec: CollectionSpec) -> dict[str, Any] | None:
    """Check ``out`` can hold this collection; return the manifest if it is already complete."""
    dataset_id = spec.dataset_id()
    claim_directory(out, dataset_id, dataclasses.asdict(spec))
    if (out / schema.MANIFEST_NAME).is_file():
        manifest = read_manifest(out)
        if manifest.get("dataset_id") == dataset_id:
            damaged = damaged_shards(out, manifest)
            if not damaged:
                return manifest
            # Repair: drop what no longer matches the manifest, then re-collect those units.
            log.warning("re-collecting %d missing or damaged shards: %s", len(damaged), ", ".join(damaged))
            for name in damaged:
                (out / name).unlink(missing_ok=True)
            (out / schema.MANIFEST_NAME).unlink()
    return None


def damaged_shards(out: Path, manifest: dict[str, Any]) -> list[str]:
    """Shards the manifest lists that are missing or whose checksum differs from it."""
    damaged = []
    for entry in manifest.get("shards", []):
        path = out / entry["file"]
        if not path.is_file() or file_sha256(path) != entry.get("sha256"):
            damaged.append(entry["file"])
    return damaged


def _finished_units(out: Path, spec: CollectionSpec) -> set[int]:
    """Units whose shard is on disk, readable and belongs to this collection."""
    dataset_id = spec.dataset_id()
    done = set()
    for unit in range(spec.num_units):
        path = out / schema.SHARD_PATTERN.format(unit)
        if not path.exists():
            continue
        try:
            with open_shard(path) as h5:
                metadata = shard_metadata(h5, path)
                count = len(h5[f"{schema.EPISODES_GROUP}/lengths"])
        except (UserError, OSError, KeyError) as err:
            log.warning("re-collecting unreadable shard %s (%s)", path.name, err)
            path.unlink()
            continue
        if metadata.get("dataset_id") == dataset_id and count == len(spec.unit_episodes(unit)):
            done.add(unit)
        else:
            log.warning("re-collecting shard %s: it does not match this collection", path.name)
            path.unlink()
    return done


@dataclass
class CollectResult:
    manifest: dict[str, Any]
    units_run: int
    units_skipped: int
    steps_run: int
    seconds: float
    retries: list = field(default_factory=list)  # RetryRecords whose task_index is the unit number

    @property
    def steps_per_second(self) -> float:
        return self.steps_run / self.seconds if self.seconds > 0 else 0.0


def collect(
    spec: CollectionSpec,
    out: Path,
    *,
    executor: ExecutorConfig | None = None,
    created_by: str = "fusiondrive.data.collect.collect",
    progress: bool = True,
) -> CollectResult:
    """Collect (or finish collecting) ``spec`` into ``out``; returns what was done and the manifest."""
    out = Path(out)
    executor = executor or ExecutorConfig()
    executor.validate()
    with locks.hold(out, "collect"):
        return _collect_locked(spec, out, executor, created_by, progress)


def _collect_locked(
    spec: CollectionSpec, out: Path, executor: ExecutorConfig, created_by: str, progress: bool
) -> CollectResult:
    from tqdm import tqdm

    from fusiondrive.envs import make_safe_drive_env

    started = time.perf_counter()
    complete = _prepare_directory(out, spec)
    if complete is not None:
        return CollectResult(complete, 0, spec.num_units, 0, 0.0)
    remove_stale_temp_files(out)
    done = _finished_units(out, spec)
    dataset_id = spec.dataset_id()
    tasks = [
        UnitTask(
            unit=unit,
            shard_path=str(out / schema.SHARD_PATTERN.format(unit)),
            dataset_id=dataset_id,
            plans=tuple(plan_episode(spec, i) for i in spec.unit_episodes(unit)),
        )
        for unit in range(spec.num_units)
        if unit not in done
    ]
    done_episodes = sum(len(spec.unit_episodes(u)) for u in done)
    steps_run = 0
    units_finished = len(done)
    run = run_tasks(functools.partial(make_safe_drive_env, spec.env_config), _run_unit, tasks, executor)
    try:
        with tqdm(
            total=spec.episodes,
            initial=done_episodes,
            unit="ep",
            desc="collect",
            disable=not progress,
            dynamic_ncols=True,
        ) as bar:
            for _, summary in run:
                steps_run += summary["steps"]
                units_finished += 1
                elapsed = time.perf_counter() - started
                bar.set_postfix(
                    steps=steps_run, steps_per_s=f"{steps_run / max(elapsed, 1e-9):.0f}", refresh=False
                )
                bar.update(summary["episodes"])
    except KeyboardInterrupt:
        run.close()
        remove_stale_temp_files(out)
        raise Interrupted(
            f"collection stopped; {units_finished} of {spec.num_units} work units are saved in {out}; "
            "re-run the same command to collect the rest"
        ) from None
    remove_stale_temp_files(out)  # a worker killed while writing leaves its temp file behind
    collection = {
        **dataclasses.asdict(spec),
        "scenario_seed_rule": scenario_seed_rule(spec.seed),
        "road_rule": "roads[episode index % len(roads)]",
        "evaluation_seed_start": EVAL_SEED_START,
        "driver_levels": _level_definitions(spec),
    }
    manifest = write_manifest(
        out,
        dataset_id=dataset_id,
        env_config=spec.env_config,
        collection=collection,
        created_by=created_by,
        shard_files=[out / schema.SHARD_PATTERN.format(u) for u in range(spec.num_units)],
    )
    # Report retries by unit number (the executor counts positions in this run's task list).
    retries = [dataclasses.replace(r, task_index=tasks[r.task_index].unit) for r in run.retries]
    return CollectResult(manifest, len(tasks), len(done), steps_run, time.perf_counter() - started, retries)


def _level_definitions(spec: CollectionSpec) -> dict[str, Any]:
    """The sampling ranges of every level used, so the metadata says how drivers were drawn."""
    from fusiondrive.envs import DRIVER_LEVELS

    return {level: dataclasses.asdict(DRIVER_LEVELS[level]) for level in spec.level_mixture}
