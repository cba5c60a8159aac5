"""The IDM expert as a Policy, on the real simulator; expert target parsing."""

from __future__ import annotations

import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval.expert import ExpertPolicy, expert_spec, parse_expert_target


def test_parse_expert_target():
    assert parse_expert_target("expert:aggressive") == "aggressive"
    assert parse_expert_target("runs/fusion-0") is None
    with pytest.raises(UserError, match="expert:normal"):
        parse_expert_target("expert:superhuman")


def test_each_level_has_one_fixed_spec():
    assert expert_spec("normal") == expert_spec("normal")
    assert expert_spec("normal").level == "normal"
    assert expert_spec("cautious").target_speed_kph < expert_spec("reckless").target_speed_kph


def test_expert_needs_the_envs():
    with pytest.raises(ValueError, match="envs="):
        ExpertPolicy("normal").reset(1)


@pytest.mark.metadrive
def test_expert_drives_the_real_env_reproducibly():
    from fusiondrive.envs import EnvConfig, SafeDriveEnv
    from fusiondrive.eval.rollout import EpisodeTask, WorkerState, run_episode

    env = SafeDriveEnv(EnvConfig(roads=("straight",), horizon=80, modalities=("state",)))
    try:
        state = WorkerState(env=env, policy=ExpertPolicy("normal"))
        task = EpisodeTask(seed=1_000_003, road="straight", horizon=80)
        first = run_episode(state, task).record
        second = run_episode(state, task).record
    finally:
        env.close()
    assert first == second
    assert 0 < first.length <= 80
    assert first.reward > 0  # the IDM drives forward
    assert first.cost == pytest.approx(first.cost_collision + first.cost_out_of_road + first.cost_overspeed)
