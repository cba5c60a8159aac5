"""``fusiondrive drive``: a person drives the env; every finished episode becomes a shard.

A drive dataset follows the collector's scenario plan: episode ``i`` with seed ``S`` is scenario
seed ``collect.scenario_seed(S, i)`` on road ``roads[i % len(roads)]``, so human and IDM episodes of the
same seed drive the same scenarios. Each finished episode is written at once as its own shard
(atomically, with the collector's writer) and the manifest is rewritten after it, so after every
episode the directory is a complete, valid dataset: quitting (Esc, closing the window, Ctrl-C)
loses only the episode being driven. Re-running the same command drives the episodes not yet
driven, the discarded one first; a larger ``--episodes`` extends the dataset, and several people
(``--driver``) can add to the same one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusiondrive import locks
from fusiondrive.data import schema
from fusiondrive.data.collect import (
    MAX_EPISODES,
    build_spec,
    claim_directory,
    damaged_shards,
    scenario_seed,
    scenario_seed_rule,
)
from fusiondrive.data.recorder import EpisodeRecorder
from fusiondrive.data.storage import (
    EpisodeRecord,
    open_shard,
    read_manifest,
    remove_stale_temp_files,
    shard_metadata,
    write_manifest,
    write_shard,
)
from fusiondrive.errors import Interrupted, UserError
from fusiondrive.fsio import write_errors
from fusiondrive.spec import EVAL_SEED_START

DRIVER_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,39}")
# How long the outcome of an episode stays on screen before the next one starts.
OUTCOME_SECONDS = 1.5


@dataclass(frozen=True)
class DriveSpec:
    """What defines a drive dataset's scenarios (not who drives, nor how many episodes)."""

    preset: str  # the collect preset whose env settings the episodes use
    seed: int
    env_config: dict[str, Any]

    def record(self) -> dict[str, Any]:
        return {"source": schema.SOURCE_HUMAN, **dataclasses.asdict(self)}

    def dataset_id(self) -> str:
        canonical = json.dumps(self.record(), sort_keys=True)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]

    def scenario(self, index: int) -> tuple[int, str]:
        """Scenario seed and road of episode ``index`` (the collector's rule)."""
        roads = self.env_config["roads"]
        return scenario_seed(self.seed, index), roads[index % len(roads)]


def build_drive_spec(
    preset: str = "quick",
    *,
    roads: list[str] | None = None,
    density: float | None = None,
    traffic_style: str | None = None,
    seed: int | None = None,
    bev: bool | None = None,
    leader: bool | None = None,
) -> DriveSpec:
    """Preset + overrides -> a checked ``DriveSpec``; the same options and checks as ``collect``."""
    spec = build_spec(
        preset, roads=roads, density=density, traffic_style=traffic_style, seed=seed, bev=bev, leader=leader
    )
    return DriveSpec(preset=preset, seed=spec.seed, env_config=spec.env_config)


def check_driver_name(name: str) -> str:
    if not isinstance(name, str) or not DRIVER_NAME.fullmatch(name):
        raise UserError(
            f"--driver {name!r} is not a usable name; give 1-40 letters, digits, '_', '.' or '-', "
            "starting with a letter or digit (e.g. --driver alice)"
        )
    return name


def check_episode_count(episodes: int) -> int:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= MAX_EPISODES:
        raise UserError(f"--episodes must be an integer in [1, {MAX_EPISODES}], got {episodes!r}")
    return episodes


def human_episode_fields(index: int, scenario_seed: int, road: str, driver: str) -> dict[str, Any]:
    """The episode-table fields of a human episode: no IDM driver, so no driver parameters."""
    parameters = {
        name: (np.nan if spec.dtype.kind == "f" else False)
        for name, spec in schema.DRIVER_PARAM_FIELDS.items()
    }
    return {
        "index": index,
        "seeds": scenario_seed,
        "driver_seeds": schema.NO_DRIVER_SEED,
        "roads": road,
        "levels": schema.HUMAN_LEVEL,
        "sources": schema.SOURCE_HUMAN,
        "drivers": driver,
        **parameters,
    }


def outcome_text(record: EpisodeRecord) -> str:
    info = record.info
    if info["collision"]:
        what = "crashed"
    elif info["out_of_road"]:
        what = "off the road"
    elif info["success"]:
        what = "arrived"
    else:
        what = "time is up"
    return f"{what}, cost {float(np.sum(record.steps['costs'])):.2f}"


@dataclass
class DriveResult:
    manifest: dict[str, Any] | None  # None when nothing has been driven yet
    finished_before: int  # episodes the directory already held
    driven: list[int]  # indices finished in this session
    discarded: int | None  # the episode being driven when the person quit (not saved)
    quit: bool = False  # the person quit before driving all the episodes asked for

    @property
    def finished(self) -> int:
        return self.finished_before + len(self.driven)


class _Screen:
    """The window (if any) and the real-time pacing of one session."""

    def __init__(self, window: Any | None, frame_seconds: float):
        self.window = window
        self.frame_seconds = frame_seconds
        self._next_frame = time.perf_counter()
        self._route = None

    def start_episode(self, env: Any) -> None:
        if self.window is not None:
            from fusiondrive.envs.manual import route_points

            self._route = route_points(env)  # fixed for the episode

    def show(self, env: Any, hud: Any, banner: str | None = None) -> None:
        if self.window is not None:
            from fusiondrive.envs.manual import top_down_frame, world_to_view

            vehicle = env.vehicle
            route_px = world_to_view(self._route, vehicle.position, vehicle.heading_theta)
            self.window.draw(top_down_frame(env), hud, banner, route_px)

    def wait_frame(self) -> None:
        if self.frame_seconds <= 0:
            return
        self._next_frame += self.frame_seconds
        delay = self._next_frame - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:
            self._next_frame = time.perf_counter()  # fell behind: do not rush to catch up


class _Quit(Exception):
    """The person quit; ``started``: during the episode (its steps are lost), not before it."""

    def __init__(self, started: bool):
        super().__init__()
        self.started = started


def _drive_one(
    env: Any, spec: DriveSpec, index: int, driver: str, controls: Any, screen: _Screen, label: tuple[int, int]
) -> EpisodeRecord:
    """One episode with a person at the controls; ``_Quit`` if they quit before it ended."""
    from fusiondrive.envs.manual import hud_from_env, next_action

    scenario_seed, road = spec.scenario(index)
    obs, _ = env.reset(seed=scenario_seed, options={"road": road})
    screen.start_episode(env)
    recorder = EpisodeRecorder(obs)
    action = np.zeros(2, dtype=np.float32)
    started = False
    while True:
        wanted = controls.poll()
        if controls.quit_requested:
            raise _Quit(started)
        if not started and not wanted.active:  # the car waits until the person is ready
            screen.show(env, hud_from_env(env, 0.0, *label, driver), "press a drive key to start")
            screen.wait_frame()
            continue
        started = True
        action = next_action(action, wanted)
        ended = recorder.step(action, *env.step(action))
        screen.show(env, hud_from_env(env, recorder.cost_so_far, *label, driver))
        if ended:
            break
        screen.wait_frame()
    record = recorder.finish(human_episode_fields(index, scenario_seed, road, driver))
    if screen.window is not None and screen.frame_seconds > 0:
        screen.show(env, hud_from_env(env, recorder.cost_so_far, *label, driver), outcome_text(record))
        time.sleep(OUTCOME_SECONDS)
    return record


def _finished_episodes(out: Path, spec: DriveSpec) -> dict[int, str]:
    """Episode index -> shard file of every episode already driven into ``out``."""
    manifest_path = out / schema.MANIFEST_NAME
    if manifest_path.is_file():
        damaged = damaged_shards(out, read_manifest(out))
        if damaged:
            raise UserError(
                f"{out} has missing or modified shards ({', '.join(damaged)}); recorded driving cannot be "
                "re-collected, so nothing is deleted: restore them, or move them and manifest.json away "
                "and re-run to rebuild the manifest from the shards that are left"
            )
    finished: dict[int, str] = {}
    dataset_id = spec.dataset_id()
    for path in sorted(out.glob(schema.SHARD_GLOB)):
        with open_shard(path) as h5:
            metadata = shard_metadata(h5, path)
        if metadata.get("dataset_id") != dataset_id:
            raise UserError(f"shard {path.name} in {out} belongs to another dataset; move it away and re-run")
        for index in metadata.get("episode_indices", []):
            finished[int(index)] = path.name
    return finished


def drive(
    spec: DriveSpec,
    out: Path,
    *,
    driver: str,
    episodes: int,
    controls: Any,
    window: Any | None = None,
    env: Any | None = None,
    realtime: bool = True,
    created_by: str = "fusiondrive.data.human.drive",
    on_episode: Callable[[int, EpisodeRecord], None] | None = None,
) -> DriveResult:
    """Drive the episodes of ``spec`` that ``out`` lacks, up to ``episodes`` in all.

    ``controls`` is a ``ManualInput`` (or anything with ``poll()`` and ``quit_requested``);
    ``env`` a ``SafeDriveEnv`` with this spec's env config (made here when None); ``realtime``
    paces steps at the simulator's own rate (10 per second).
    """
    out = Path(out)
    check_driver_name(driver)
    check_episode_count(episodes)
    with locks.hold(out, "drive"):
        claim_directory(out, spec.dataset_id(), spec.record())
        remove_stale_temp_files(out)
        finished = _finished_episodes(out, spec)
        result = DriveResult(
            manifest=read_manifest(out) if (out / schema.MANIFEST_NAME).is_file() else None,
            finished_before=len(finished),
            driven=[],
            discarded=None,
        )
        todo = [i for i in range(episodes) if i not in finished]
        if not todo:
            return result
        own_env = env is None
        if own_env:
            from fusiondrive.envs import EnvConfig, SafeDriveEnv

            env = SafeDriveEnv(EnvConfig.from_dict(spec.env_config))
        elif env.config.to_dict() != spec.env_config:
            raise ValueError("drive() needs a SafeDriveEnv with the spec's env config")
        md_config = env.metadrive.config
        screen = _Screen(
            window, md_config["physics_world_step_size"] * md_config["decision_repeat"] if realtime else 0.0
        )
        try:
            for index in todo:
                try:
                    record = _drive_one(env, spec, index, driver, controls, screen, (index + 1, episodes))
                except _Quit as quit_:
                    result.quit = True
                    result.discarded = index if quit_.started else None
                    break
                shard = out / schema.SHARD_PATTERN.format(index)
                with write_errors(shard):
                    write_shard(
                        shard,
                        [record],
                        {"unit": index, "dataset_id": spec.dataset_id(), "episode_indices": [index]},
                    )
                result.manifest = _write_manifest(out, spec, created_by)
                result.driven.append(index)
                if on_episode is not None:
                    on_episode(index, record)
        except KeyboardInterrupt:
            remove_stale_temp_files(out)
            raise Interrupted(
                f"driving stopped; {result.finished} finished episodes are saved in {out} (the one being "
                "driven was not); re-run the same command to drive the rest"
            ) from None
        finally:
            if own_env:
                env.close()
    return result


def _write_manifest(out: Path, spec: DriveSpec, created_by: str) -> dict[str, Any]:
    collection = {
        **spec.record(),
        "scenario_seed_rule": scenario_seed_rule(spec.seed),
        "road_rule": "roads[episode index % len(roads)]",
        "evaluation_seed_start": EVAL_SEED_START,
    }
    return write_manifest(
        out,
        dataset_id=spec.dataset_id(),
        env_config=spec.env_config,
        collection=collection,
        created_by=created_by,
    )
