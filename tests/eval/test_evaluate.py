"""Evaluation with a fake simulator and policy: counting, seeds, settings, retries, output."""

from __future__ import annotations

import functools
import json

import pytest

from fusiondrive.envs.config import EnvConfig
from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import (
    DYNAMICS_DENSITY_FACTOR,
    SCHEMA_VERSION,
    TargetInfo,
    evaluate,
    load_evaluation,
    plan_episodes,
)
from tests.eval.fakes import fake_episode_length, make_constant_policy, make_fake_env, make_state_only_policy

DATASET_SEEDS = set(range(100))
DATASET_ROADS = ("straight", "curve", "roundabout")


def fake_target(density: float = 0.2) -> TargetInfo:
    return TargetInfo(
        target="fake-run",
        kind="run",
        method="fake-algo",
        training_seed=3,
        env_config=EnvConfig(roads=DATASET_ROADS, traffic_density=density, horizon=1000).to_dict(),
        dataset_seeds=set(DATASET_SEEDS),
        policy_factory=make_constant_policy,
        checkpoint_fingerprint="sha256:fake",
    )


def run(tmp_path, **overrides):
    kwargs = dict(
        target="fake-run",
        setting="policy-mismatch",
        episodes=6,
        start_seed=100,
        workers=1,
        out=tmp_path / "eval.json",
        env_factory=make_fake_env,
        target_info=fake_target(),
        verbose=False,
    )
    kwargs.update(overrides)
    return evaluate(**kwargs)


def test_every_episode_counted_despite_very_different_lengths(tmp_path):
    result = run(tmp_path, episodes=9, workers=2)
    records = result["episodes"]
    assert [r["seed"] for r in records] == list(range(100, 109))
    lengths = [r["length"] for r in records]
    assert lengths == [fake_episode_length(s) for s in range(100, 109)]
    assert max(lengths) > 10 * min(lengths)  # the test premise: lengths really differ
    assert result["aggregates"]["overall"]["episodes"] == 9
    assert result["throughput"]["env_steps"] == sum(lengths)


def test_roads_spread_evenly(tmp_path):
    result = run(tmp_path, episodes=7)
    roads = [r["road"] for r in result["episodes"]]
    counts = {road: roads.count(road) for road in DATASET_ROADS}
    assert max(counts.values()) - min(counts.values()) <= 1
    assert sum(counts.values()) == 7
    assert plan_episodes(5, 4, ("a", "b")) == [(5, "a"), (6, "b"), (7, "a"), (8, "b")]


def test_seed_overlap_refused_and_nothing_written(tmp_path):
    with pytest.raises(UserError, match="--start-seed 100"):
        run(tmp_path, start_seed=95)
    assert list(tmp_path.iterdir()) == []


def test_seed_overlap_override_is_recorded(tmp_path):
    result = run(tmp_path, start_seed=97, episodes=4, allow_seed_overlap=True)
    assert result["config"]["seed_overlap_allowed"] is True
    assert result["config"]["overlapping_seeds"] == [97, 98, 99]
    assert "--allow-seed-overlap" in result["config"]["command"]


def test_dynamics_mismatch_multiplies_density(tmp_path):
    policy = run(tmp_path, out=tmp_path / "p.json")
    dynamics = run(tmp_path, setting="dynamics-mismatch", out=tmp_path / "d.json")
    assert policy["config"]["traffic_density"] == pytest.approx(0.2)
    assert dynamics["config"]["traffic_density"] == pytest.approx(0.2 * DYNAMICS_DENSITY_FACTOR)
    assert dynamics["config"]["env_config"]["traffic_density"] == pytest.approx(0.3)
    # The fake reward carries the density the env was really built with.
    per_step = [r["reward"] / r["length"] - 0.01 * r["seed"] for r in dynamics["episodes"]]
    assert per_step == pytest.approx([1.0 + 0.3] * len(per_step))
    # Everything else about the context is the dataset's.
    assert dynamics["config"]["roads"] == policy["config"]["roads"] == list(DATASET_ROADS)


def test_dynamics_mismatch_beyond_max_density_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="traffic_density"):
        run(tmp_path, setting="dynamics-mismatch", target_info=fake_target(density=0.8))


def test_worker_crash_is_retried_with_same_seed_and_logged(tmp_path):
    flag = tmp_path / "crash-once"
    flag.write_text("1")
    factory = functools.partial(make_fake_env, crash_flag=str(flag))
    result = run(tmp_path, episodes=3, env_factory=factory, out=tmp_path / "out" / "eval.json")
    assert not flag.exists()  # the crash really happened
    assert len(result["retries"]) == 1
    retry = result["retries"][0]
    assert retry["seed"] == 100 and retry["episode_index"] == 0
    records = result["episodes"]
    assert [r["seed"] for r in records] == [100, 101, 102]
    assert [r["retries"] for r in records] == [1, 0, 0]
    assert records[0]["length"] == fake_episode_length(100)  # re-run from the start, fully
    assert result["aggregates"]["overall"]["retries"] == 1


def test_output_schema_and_atomic_write(tmp_path):
    out = tmp_path / "nested" / "eval.json"
    result = run(tmp_path, out=out, target_return=300.0, cost_budget=1.0)
    assert sorted(p.name for p in out.parent.iterdir()) == ["eval.json"]  # no temp files left
    data = load_evaluation(out)
    assert data["schema_version"] == SCHEMA_VERSION
    config = data["config"]
    for key in (
        "checkpoint_fingerprint",
        "setting",
        "seeds",
        "traffic_density",
        "roads",
        "target_return",
        "cost_budget",
        "package_version",
        "command",
        "method",
        "training_seed",
    ):
        assert key in config
    assert config["target_return"] == 300.0 and config["cost_budget"] == 1.0
    assert config["training_seed"] == 3
    episode = data["episodes"][0]
    for key in (
        "seed",
        "road",
        "reward",
        "cost",
        "cost_collision",
        "cost_out_of_road",
        "cost_overspeed",
        "length",
        "success",
        "arrival",
        "collision",
        "out_of_road",
        "overspeed_steps",
        "retries",
    ):
        assert key in episode
    # costs are the sum of their three terms
    for ep in data["episodes"]:
        assert ep["cost"] == pytest.approx(
            ep["cost_collision"] + ep["cost_out_of_road"] + ep["cost_overspeed"]
        )
    assert set(data["aggregates"]["per_road"]) == set(DATASET_ROADS)
    # the policy was timed: a positive time per step, and the fake policy is far below a second
    assert 0.0 < data["throughput"]["policy_ms_per_step"] < 1000.0
    assert result["aggregates"] == json.loads(out.read_text())["aggregates"]


def test_record_frames_writes_one_clip_per_road(tmp_path):
    import numpy as np

    result = run(tmp_path, episodes=4, record_frames=True)
    frames_file = tmp_path / result["config"]["frames_file"]
    with np.load(frames_file) as frames:
        roads = {key.split("/")[0] for key in frames.files}
        assert roads == set(DATASET_ROADS)
        assert frames["straight/bev"].shape[1:] == (84, 84, 5)
        assert len(frames["straight/bev"]) == len(frames["straight/speed_kph"])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"episodes": 0}, "--episodes"),
        ({"episodes": -3}, "--episodes"),
        ({"setting": "weather-mismatch"}, "unknown setting"),
        ({"backend": "slurm"}, "unknown backend"),
        ({"workers": 0}, "workers"),
        ({"roads": "straight,moon"}, "unknown road"),
        ({"roads": "intersection"}, "not in the dataset"),
        ({"start_seed": -1}, "--start-seed"),
        ({"out": "eval.txt"}, ".json"),
    ],
)
def test_bad_input_is_a_one_line_user_error(tmp_path, overrides, message):
    with pytest.raises(UserError, match=message) as err:
        run(tmp_path, **overrides)
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_ray_without_the_extra_is_a_user_error(tmp_path, monkeypatch):
    import importlib.util

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real_find_spec(name, *a)
    )
    with pytest.raises(UserError, match="fusiondrive\\[ray\\]"):
        run(tmp_path, backend="ray")


def test_missing_or_unreadable_run_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        evaluate(str(tmp_path / "nope"), "policy-mismatch", 2, 100, verbose=False)
    (tmp_path / "run").mkdir()
    with pytest.raises(UserError, match="no run.json"):
        evaluate(str(tmp_path / "run"), "policy-mismatch", 2, 100, verbose=False)
    (tmp_path / "run" / "run.json").write_text("{not json")
    with pytest.raises(UserError, match="cannot read"):
        evaluate(str(tmp_path / "run"), "policy-mismatch", 2, 100, verbose=False)


def test_expert_target_needs_data(tmp_path):
    with pytest.raises(UserError, match="--data"):
        evaluate("expert:normal", "policy-mismatch", 2, 100, verbose=False)


def test_record_frames_without_bev_in_the_dataset_hides_the_bev_from_the_policy(tmp_path):
    import dataclasses

    import numpy as np

    info = fake_target()
    info.env_config["modalities"] = ["state", "lidar"]
    info = dataclasses.replace(info, policy_factory=make_state_only_policy)
    result = run(tmp_path, episodes=3, record_frames=True, target_info=info)
    assert result["config"]["policy_modalities"] == ["state", "lidar"]
    assert "bev" in result["config"]["env_config"]["modalities"]
    with np.load(tmp_path / result["config"]["frames_file"]) as frames:
        assert frames["curve/bev"].ndim == 4


@pytest.mark.parametrize("in_process", [False, True])
def test_on_progress_counts_the_finished_episodes(tmp_path, in_process):
    seen = []
    run(tmp_path, episodes=4, in_process=in_process, on_progress=lambda d, t: seen.append((d, t)))
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
