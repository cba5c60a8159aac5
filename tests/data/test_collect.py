"""The collector on the real env (smoke preset): determinism, worker counts, resume after SIGKILL."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fusiondrive.data import schema
from fusiondrive.data.collect import EVAL_SEED_START, SEED_BLOCK, build_spec, collect, plan_episode
from fusiondrive.data.info import validate_dataset
from fusiondrive.data.sampler import OfflineDataset
from fusiondrive.executor import ExecutorConfig
from fusiondrive.spec import HIGH_DATA_SEED_START, VALIDATION_SEED_START

# Two work units of two episodes: enough to kill a run between its units, small enough to be quick.
EPISODES = 4


def assert_same_content(a: Path, b: Path) -> None:
    first, second = OfflineDataset(a), OfflineDataset(b)
    assert first.fingerprint == second.fingerprint  # shards are byte-identical, not just equal arrays
    assert first.num_episodes == second.num_episodes and first.num_steps == second.num_steps
    for name in schema.EPISODE_FIELDS:
        np.testing.assert_array_equal(first.episodes[name], second.episodes[name], err_msg=name)
    for name in schema.STEP_FIELDS:
        np.testing.assert_array_equal(first.steps[name], second.steps[name], err_msg=name)
    for m in first.modalities:
        np.testing.assert_array_equal(
            first.read_observations(m, 0, first.num_steps - 1) if m == "bev" else first.observations[m],
            second.read_observations(m, 0, second.num_steps - 1) if m == "bev" else second.observations[m],
            err_msg=m,
        )
        np.testing.assert_array_equal(first.final_observations[m], second.final_observations[m])


def test_episode_plan_is_a_function_of_seed_and_index() -> None:
    spec = build_spec("quick")
    plans = [plan_episode(spec, i) for i in range(12)]
    assert plans == [plan_episode(spec, i) for i in range(12)]
    assert [p.road for p in plans[:6]] == list(spec.env_config["roads"])  # spread evenly over roads
    assert [p.scenario_seed for p in plans] == list(range(12))
    other = build_spec("quick", seed=3)
    assert plan_episode(other, 5).scenario_seed == 3 * SEED_BLOCK + 5 < EVAL_SEED_START
    assert plan_episode(other, 5).driver != plans[5].driver
    # Collection seeds 10-99 take blocks above every evaluation range, disjoint from each other.
    tenth, last = build_spec("quick", seed=10), build_spec("quick", seed=99)
    assert plan_episode(tenth, 5).scenario_seed == HIGH_DATA_SEED_START + 5
    assert plan_episode(last, SEED_BLOCK - 1).scenario_seed == HIGH_DATA_SEED_START + 90 * SEED_BLOCK - 1
    assert HIGH_DATA_SEED_START > VALIDATION_SEED_START
    assert plan_episode(tenth, 5).driver != plan_episode(build_spec("quick", seed=0), 5).driver
    levels = {plan_episode(spec, i).driver["level"] for i in range(100)}
    assert levels == set(spec.level_mixture)  # the mixture really mixes


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "reference"
    collect(build_spec("smoke", episodes=EPISODES), out, executor=ExecutorConfig(workers=1), progress=False)
    return out


@pytest.mark.metadrive
def test_smoke_collection_is_valid(reference: Path) -> None:
    assert validate_dataset(reference) == []
    dataset = OfflineDataset(reference)
    assert dataset.num_episodes == EPISODES
    assert set(dataset.episode_roads.tolist()) == set(build_spec("smoke").env_config["roads"][:EPISODES])
    assert dataset.obs_shapes["bev"] == (84, 84, 5)
    assert dataset.scenario_seeds == set(range(EPISODES))
    ends = dataset.steps["terminals"] | dataset.steps["timeouts"]
    assert ends.sum() == dataset.num_episodes
    manifest = dataset.manifest
    spec = build_spec("smoke", episodes=EPISODES)
    assert manifest["env_config"] == spec.env_config
    assert manifest["dataset_id"] == spec.dataset_id()
    assert manifest["collection"]["level_mixture"] == spec.level_mixture
    assert set(manifest["collection"]["driver_levels"]) == set(spec.level_mixture)
    assert manifest["package_versions"]["metadrive-simulator"] == "0.4.3"
    # The recorded driver parameters are the planned ones.
    for e in range(EPISODES):
        plan = plan_episode(spec, int(dataset.episodes["index"][e]))
        assert dataset.episode_levels[e] == plan.driver["level"]
        assert dataset.episodes["target_speed_kph"][e] == plan.driver["target_speed_kph"]
        assert dataset.episode_roads[e] == plan.road


@pytest.mark.metadrive
def test_collection_is_deterministic_across_runs_and_worker_counts(reference: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    result = collect(
        build_spec("smoke", episodes=EPISODES), again, executor=ExecutorConfig(workers=2), progress=False
    )
    assert result.units_run == 2
    assert_same_content(reference, again)
    rerun = collect(
        build_spec("smoke", episodes=EPISODES), again, executor=ExecutorConfig(workers=2), progress=False
    )
    assert rerun.units_run == 0  # complete: nothing re-collected


@pytest.mark.metadrive
def test_worker_killed_mid_episode_is_replaced(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "worker-killed"
    outcome: dict = {}

    def run() -> None:
        spec = build_spec("smoke", episodes=EPISODES)
        outcome["result"] = collect(spec, out, executor=ExecutorConfig(workers=1), progress=False)

    thread = threading.Thread(target=run)
    thread.start()
    deadline = time.monotonic() + 120
    while not list(out.glob(schema.SHARD_GLOB)) and time.monotonic() < deadline:
        time.sleep(0.05)
    workers = multiprocessing.active_children()
    assert len(workers) == 1
    os.kill(workers[0].pid, signal.SIGKILL)  # the simulator dies in the middle of the second unit
    thread.join(timeout=300)
    result = outcome["result"]
    assert [(r.task_index, r.attempt) for r in result.retries] == [(1, 1)]  # unit 1, first attempt
    assert validate_dataset(out) == []
    assert_same_content(reference, out)


@pytest.mark.metadrive
def test_resume_after_sigkill(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    command = [
        sys.executable,
        "-m",
        "fusiondrive.cli",
        "collect",
        "--preset",
        "smoke",
        "--out",
        str(out),
        "--workers",
        "1",
        "--quiet",
        "--episodes",
        str(EPISODES),
    ]
    env = {**os.environ, "SDL_AUDIODRIVER": "dummy"}
    process = subprocess.Popen(
        command, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 120
    while not list(out.glob(schema.SHARD_GLOB)) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)  # the collector and its worker, mid-run
    process.wait()
    finished = list(out.glob(schema.SHARD_GLOB))
    assert len(finished) == 1, "the kill should land after the first shard and before the last"
    assert not (out / schema.MANIFEST_NAME).exists()
    resumed = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed past" in resumed.stdout
    assert validate_dataset(out) == []
    assert_same_content(reference, out)
    assert not list(out.glob(f".*{schema.TMP_SUFFIX}"))


def test_command_line_overrides_reach_the_spec() -> None:
    spec = build_spec(
        "smoke", roads=["curve", "roundabout"], density=0.3, bev=False, levels=["cautious"], seed=2
    )
    assert spec.env_config["roads"] == ["curve", "roundabout"]
    assert spec.env_config["traffic_density"] == 0.3
    assert spec.env_config["modalities"] == ["state", "lidar"]
    assert spec.level_mixture == {"cautious": 1.0}
    assert {plan_episode(spec, i).road for i in range(4)} == {"curve", "roundabout"}
    assert plan_episode(spec, 0).scenario_seed == 2 * SEED_BLOCK
    # Content arguments change the dataset id; the id is what a re-run into the same directory checks.
    assert (
        spec.dataset_id()
        != build_spec(
            "smoke", roads=["curve", "roundabout"], density=0.3, bev=False, levels=["cautious"], seed=3
        ).dataset_id()
    )
    assert build_spec("paper").episodes >= 2000 and build_spec("paper").env_config["modalities"][-1] == "bev"
    assert build_spec("quick").env_config["roads"] == build_spec("paper").env_config["roads"]
    # The leader vector is opt-in (no preset records it yet), and asking for it is content.
    assert "leader" not in build_spec("quick").env_config["modalities"]
    with_leader = build_spec("quick", leader=True)
    assert with_leader.env_config["modalities"] == ["state", "lidar", "leader"]
    assert build_spec("paper", leader=True).env_config["modalities"] == ["state", "lidar", "leader", "bev"]
    assert with_leader.dataset_id() != build_spec("quick").dataset_id()
