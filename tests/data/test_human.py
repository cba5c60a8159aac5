"""`fusiondrive drive` without a person: scripted key events go through pygame's event queue.

SDL's dummy video driver stands in for a screen. One simulator for the module (one engine per
process); a straight road at low density takes ~100-150 steps to the goal (about a second).
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import json
from pathlib import Path

import numpy as np
import pygame
import pytest

from fusiondrive.cli import main
from fusiondrive.data import schema
from fusiondrive.data.human import build_drive_spec, drive
from fusiondrive.data.info import summarize, validate_dataset
from fusiondrive.data.sampler import OfflineDataset
from fusiondrive.envs import EnvConfig, SafeDriveEnv
from fusiondrive.envs.manual import (
    KEY_BINDINGS,
    DriveWindow,
    ManualInput,
    controls_from_keys,
    next_action,
)

pytestmark = pytest.mark.metadrive

SPEC = build_drive_spec("quick", roads=["straight"], density=0.05, bev=False)
# Poll number -> key events. Throttle, coast, a short tap right, throttle, a brake tap, then
# throttle held to the goal: every control is exercised and the car stays in its lane.
SCRIPT = {
    0: [(pygame.KEYDOWN, pygame.K_UP)],
    20: [(pygame.KEYUP, pygame.K_UP)],
    25: [(pygame.KEYDOWN, pygame.K_RIGHT)],
    27: [(pygame.KEYUP, pygame.K_RIGHT)],
    40: [(pygame.KEYDOWN, pygame.K_w)],
    55: [(pygame.KEYUP, pygame.K_w)],
    58: [(pygame.KEYDOWN, pygame.K_s)],
    60: [(pygame.KEYUP, pygame.K_s)],
    70: [(pygame.KEYDOWN, pygame.K_UP)],
}


class ScriptedKeys:
    """An event source that posts its scheduled key events into pygame's queue, then reads the
    queue as the real command does; ``after_episode`` schedules more (e.g. Escape) relative to now."""

    def __init__(self, script: dict[int, list[tuple[int, int]]]):
        self.script = {k: list(v) for k, v in script.items()}
        self.polls = 0
        self.held_log: list[set[str]] = []  # the keys held after each poll, for checking actions
        self._held: set[str] = set()

    def __call__(self) -> list:
        for kind, key in self.script.get(self.polls, []):
            pygame.event.post(pygame.event.Event(kind, key=key))
            if key in KEY_BINDINGS:
                (self._held.add if kind == pygame.KEYDOWN else self._held.discard)(KEY_BINDINGS[key])
        self.polls += 1
        self.held_log.append(set(self._held))
        return pygame.event.get()

    def later(self, polls: int, events: list[tuple[int, int]]) -> None:
        self.script.setdefault(self.polls + polls, []).extend(events)


@pytest.fixture(scope="module")
def env():
    environment = SafeDriveEnv(EnvConfig.from_dict(SPEC.env_config))
    yield environment
    environment.close()


@pytest.fixture()
def event_queue():
    """pygame's event queue without a window (drawing is slow; the first test draws)."""
    pygame.display.init()
    yield
    pygame.display.quit()


@pytest.fixture()
def window():
    shown = DriveWindow()
    yield shown
    shown.close()


def _drive(env, window, out: Path, keys: ScriptedKeys, *, episodes: int, driver: str = "tester", **kwargs):
    return drive(
        SPEC,
        out,
        driver=driver,
        episodes=episodes,
        controls=ManualInput(keys),
        window=window,
        env=env,
        realtime=False,
        **kwargs,
    )


def test_scripted_keys_drive_a_straight_road_to_the_goal(env, window, tmp_path: Path, capsys) -> None:
    out = tmp_path / "human"
    keys = ScriptedKeys(SCRIPT)
    result = _drive(env, window, out, keys, episodes=1)
    assert result.driven == [0] and result.discarded is None
    assert validate_dataset(out) == []
    dataset = OfflineDataset(out)
    assert dataset.num_episodes == 1
    table = dataset.episodes
    assert bool(table["success"][0]), "the scripted drive no longer reaches the goal"
    assert table["sources"][0] == schema.SOURCE_HUMAN and table["drivers"][0] == "tester"
    assert table["levels"][0] == schema.HUMAN_LEVEL and table["seeds"][0] == SPEC.scenario(0)[0]
    assert np.isnan(table["target_speed_kph"][0]) and table["driver_seeds"][0] == schema.NO_DRIVER_SEED

    # Actions match the keys: fold the pure mapping over what was held at each driving poll.
    actions = dataset.steps["actions"]
    expected, action = [], np.zeros(2, np.float32)
    for held in keys.held_log[: len(actions)]:  # the first poll already holds Up: no waiting polls
        action = next_action(action, controls_from_keys(held))
        expected.append(action)
    np.testing.assert_array_equal(actions, np.array(expected))
    assert (actions[:, 0] < 0).any() and (actions[:, 1] < 0).any()  # the right tap and the brake tap
    assert actions[0].tolist() == [0.0, 0.25]

    # Rewards and costs match a replay of the recorded actions in the same scenario.
    seed, road = SPEC.scenario(0)
    env.reset(seed=seed, options={"road": road})
    replay: dict[str, list] = {
        name: [] for name in ("rewards", "costs", "cost_collision", "cost_out_of_road", "cost_overspeed")
    }
    for row in actions:
        _, reward, terminated, truncated, info = env.step(row)
        replay["rewards"].append(reward)
        for name in list(replay)[1:]:
            replay[name].append(info["cost" if name == "costs" else name])
    assert terminated and not truncated
    for name, values in replay.items():
        np.testing.assert_array_equal(dataset.steps[name], np.asarray(values, np.float32), err_msg=name)

    # The route drawn in the window runs from the start of the road to the goal.
    from fusiondrive.envs.manual import route_points, world_to_view

    env.reset(seed=seed, options={"road": road})
    route, vehicle = route_points(env), env.vehicle
    goal = vehicle.navigation.final_lane.position(vehicle.navigation.final_lane.length, 0)
    assert np.linalg.norm(route[-1] - np.asarray(goal)[:2]) < 3 * EnvConfig().lane_width
    ahead = world_to_view(route, vehicle.position, vehicle.heading_theta)
    assert ahead[-1, 1] < ahead[0, 1]  # the goal is up the screen, ahead of the car

    # dataset info reports the human driver as its own source.
    assert main(["dataset", "info", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["valid"] and set(report["summary"]["by_source"]) == {"human tester"}


def test_quitting_mid_episode_keeps_finished_episodes_and_resumes(env, event_queue, tmp_path: Path) -> None:
    out = tmp_path / "human"
    keys = ScriptedKeys({0: [(pygame.KEYDOWN, pygame.K_UP)]})

    def quit_soon(index, record):  # Escape ten polls into the next episode
        keys.later(10, [(pygame.KEYDOWN, pygame.K_ESCAPE)])

    first = _drive(env, None, out, keys, episodes=3, on_episode=quit_soon)
    assert first.driven == [0] and first.discarded == 1 and first.quit
    assert validate_dataset(out) == [] and OfflineDataset(out).num_episodes == 1
    fingerprint = OfflineDataset(out).fingerprint

    # The same command resumes with the discarded episode; another person may add to it.
    keys = ScriptedKeys({0: [(pygame.KEYDOWN, pygame.K_UP)]})
    second = _drive(env, None, out, keys, episodes=3, driver="bob")
    assert second.finished_before == 1 and second.driven == [1, 2]
    dataset = OfflineDataset(out)
    assert dataset.episodes["index"].tolist() == [0, 1, 2]
    assert dataset.episodes["seeds"].tolist() == [SPEC.scenario(i)[0] for i in range(3)]
    assert dataset.episode_drivers.tolist() == ["tester", "bob", "bob"]
    assert dataset.fingerprint != fingerprint and validate_dataset(out) == []
    summary = summarize(dataset)
    assert {k: v["episodes"] for k, v in summary["by_source"].items()} == {"human tester": 1, "human bob": 2}

    # Quitting before the car moved loses nothing: there is no episode to discard.
    before_start = ScriptedKeys({0: [(pygame.KEYDOWN, pygame.K_ESCAPE)]})
    fourth = _drive(env, None, out, before_start, episodes=4)
    assert fourth.quit and fourth.discarded is None and fourth.driven == []

    # Complete: nothing to drive, nothing touched.
    third = _drive(env, None, out, ScriptedKeys({}), episodes=3)
    assert third.driven == [] and third.finished == 3
    assert OfflineDataset(out).fingerprint == dataset.fingerprint
