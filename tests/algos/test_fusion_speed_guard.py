"""FUSION's world-model speed guard (``speed_guard_margin_kph``) and the ``delta`` dynamics target."""

import dataclasses

import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import GUARD_THROTTLES, THROTTLE, FusionAlgorithm, FusionConfig
from fusiondrive.errors import UserError
from fusiondrive.models.distributions import gaussian_nll
from fusiondrive.spec import STATE_SPEED_INDEX, leader_vector, speed_kph_from_state, traffic_vector
from tests.algos.helpers_fusion import TINY, make_batch, tiny_spec, window_batch


def make_algo(modalities=("state", "lidar"), speed_limit_kph=40.0, **overrides) -> FusionAlgorithm:
    torch.manual_seed(0)
    config = FusionConfig(modalities=modalities, context_length=4, **{**TINY, **overrides})
    spec = dataclasses.replace(tiny_spec(modalities), speed_limit_kph=speed_limit_kph)
    return FusionAlgorithm(config, spec)


def random_obs(rng, size=2):
    return {"state": rng.random((size, 19), np.float32), "lidar": rng.random((size, 240), np.float32)}


def test_speed_is_read_from_the_state_vector_as_metadrive_writes_it():
    # StateObservation: (v + 1) / (max_speed + 1) with the default 80 km/h vehicle.
    assert speed_kph_from_state(np.float32((35.0 + 1.0) / 81.0)) == pytest.approx(35.0, abs=1e-4)
    assert speed_kph_from_state(0.0) == -1.0


def test_delta_target_predicts_the_change_and_the_next_state_is_the_current_plus_it():
    algo = make_algo(("state", "bev"), dynamics_target="delta")
    batch = make_batch(algo.spec, size=2, horizon=4, pad=(1, 0))
    out = algo.model(batch)
    targets, bases = algo.model.dynamics_targets(batch, out)
    normalizer = algo.model.normalizer
    now = normalizer.forward_some({"state": batch.obs["state"]})["state"]
    then = normalizer.forward_some({"state": batch.next_obs["state"]})["state"]
    torch.testing.assert_close(targets["state"], then - now)
    torch.testing.assert_close(bases["state"], now)
    assert "bev" not in bases  # an image predicts the next frame's feature either way
    # L_dyn fits the change.
    losses = algo.compute_losses(batch, with_bisim=False)
    mean, log_std = algo.model.dynamics_heads["state"](out.action_out)
    nll = gaussian_nll(mean, log_std, then - now) / then.shape[-1]
    torch.testing.assert_close(losses["dyn_state"], nll[batch.mask].mean())
    # The default target is the next vector itself.
    targets, bases = make_algo(("state",)).model.dynamics_targets(batch, out)
    torch.testing.assert_close(targets["state"], then)
    assert bases == {}


@pytest.mark.parametrize("target", ["next", "delta"])
def test_online_next_speed_equals_the_training_forward_of_the_same_window(target):
    """``predict_next_speed`` reads the dynamics head at the action token through the KV cache,
    expanded over candidates; the training forward of the same window must give the same speed."""
    algo = make_algo(dynamics_target=target, speed_guard_margin_kph=0.0, speed_limit_kph=1e6)
    policy = algo.policy()
    predicted = []
    original = policy.predict_next_speed

    def recording(candidates, cache, timestep, state):
        speeds = original(candidates, cache, timestep, state)
        predicted.append(speeds[:, 0].clone())  # candidate 0 is the policy's own action
        return speeds

    policy.predict_next_speed = recording
    policy.reset(2, target_return=20.0, cost_budget=1.0)
    rng = np.random.default_rng(4)
    obs_list, actions = [], []
    for _ in range(6):
        obs_list.append(random_obs(rng))
        actions.append(policy.act(obs_list[-1]))
        policy.observe(rng.random(2), np.zeros(2))
    assert not any(step.any() for step in policy.guard_trace)  # nothing is over a 1e6 km/h limit
    model, cfg = algo.model.eval(), algo.config
    horizon = cfg.context_length
    for end in (1, 6):  # the first step alone, and a full window of H steps
        start = max(0, end - horizon)
        window = window_batch(
            mask=torch.ones(2, end - start, dtype=torch.bool),
            obs={
                m: torch.as_tensor(np.stack([o[m] for o in obs_list[start:end]], 1))
                for m in ("state", "lidar")
            },
            actions=torch.as_tensor(np.stack(actions[start:end], 1)),
            rtg=torch.as_tensor(
                np.stack(policy.rtg_trace[start:end], 1) * cfg.reward_scale, dtype=torch.float32
            ),
            ctg=torch.as_tensor(
                np.stack(policy.ctg_trace[start:end], 1) * cfg.cost_scale, dtype=torch.float32
            ),
            timesteps=torch.arange(start, end).repeat(2, 1),
        )
        with torch.no_grad():
            head = model.dynamics_heads["state"].mean(model(window).action_out[:, -1])[:, STATE_SPEED_INDEX]
            if target == "delta":
                head = (
                    head
                    + model.normalizer.forward_some({"state": window.obs["state"][:, -1]})["state"][
                        :, STATE_SPEED_INDEX
                    ]
                )
            index = STATE_SPEED_INDEX
            expected = speed_kph_from_state(
                head * model.normalizer.std_state[index] + model.normalizer.mean_state[index]
            )
        torch.testing.assert_close(predicted[end - 1], expected, atol=1e-4, rtol=1e-4)


def test_guard_executes_the_highest_throttle_predicted_within_the_limit_and_remembers_it():
    algo = make_algo(speed_guard_margin_kph=2.0)  # limit 40 km/h: the guard lets through <= 38
    policy = algo.policy()
    seen = []

    def physics(candidates, cache, timestep, state):
        # A made-up world model: next speed = 30 + 10 * throttle, so throttle <= 0.8 stays <= 38.
        seen.append(candidates.clone())
        return 30.0 + 10.0 * candidates[:, :, THROTTLE]

    policy.predict_next_speed = physics
    check_ladder_steps(algo, policy, seen, limit=0.8)


def check_ladder_steps(algo, policy, seen, limit, steps=3):
    """Drive 2 envs ``steps`` steps with a made-up predictor that lets through throttles up to
    ``limit``: each step must execute the mode's throttle if it is within, else the highest ladder
    throttle within (steering untouched), flag that in ``guard_trace``, and leave the executed
    action in the context. ``seen``: the candidates the predictor was given (the first of a step
    holds the mode; candidate 0 of every call is the mode), cleared after each step."""
    policy.reset(2)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        executed = policy.act(random_obs(rng))
        own = seen[0][:, 0]
        for env in range(2):
            mode = float(own[env, THROTTLE])
            expected = mode if mode <= limit else max(t for t in GUARD_THROTTLES if t <= limit)
            assert executed[env, THROTTLE] == pytest.approx(expected)
            assert executed[env, 0] == pytest.approx(float(own[env, 0]))  # steering untouched
            assert policy.guard_trace[-1][env] == (mode > limit)
        # The context remembers the executed action, not the proposal.
        token = algo.model.embed_token(
            "action",
            torch.as_tensor(executed).unsqueeze(1),
            torch.full((2, 1), policy.t - 1, dtype=torch.long),
        )
        torch.testing.assert_close(policy.history[-1][:, -1:], token)
        policy.observe(np.zeros(2), np.zeros(2))
        seen.clear()


def test_guard_brakes_hardest_when_no_throttle_keeps_the_limit():
    policy = make_algo(speed_guard_margin_kph=0.0).policy()
    policy.predict_next_speed = lambda candidates, *rest: 60.0 + candidates[:, :, THROTTLE]
    policy.reset(1)
    executed = policy.act(random_obs(np.random.default_rng(1), size=1))
    assert executed[0, THROTTLE] == pytest.approx(-1.0)


def test_guard_settings_are_checked():
    with pytest.raises(UserError, match="speed_guard_margin_kph needs use_cewm"):
        FusionConfig(speed_guard_margin_kph=1.0, use_cewm=False)
    with pytest.raises(UserError, match="speed_guard_margin_kph needs use_cewm"):
        FusionConfig(speed_guard_margin_kph=1.0, modalities=("lidar",))
    with pytest.raises(UserError, match=">= 0"):
        FusionConfig(speed_guard_margin_kph=-1.0)
    with pytest.raises(UserError, match="dynamics_target must be one of"):
        FusionConfig(dynamics_target="next-next")
    with pytest.raises(UserError, match="does not record"):
        make_algo(speed_guard_margin_kph=1.0, speed_limit_kph=None).policy()


def test_the_cpu_safe_preset_trains_and_acts_with_its_guard(tmp_path):
    from fusiondrive.algos import load_policy
    from fusiondrive.algos.trainer import train
    from tests.algos.helpers_fusion import write_learnable_dataset

    data = write_learnable_dataset(tmp_path / "data")
    run = train(
        "fusion",
        data,
        tmp_path / "run",
        preset="cpu-safe",
        steps=4,
        overrides=TINY,
        progress=False,
        threads=1,
    )
    policy, info = load_policy(run)
    assert info.config["dynamics_target"] == "delta" and policy.speed_guard_limit == 39.0
    assert policy.default_cost_budget == 0.0
    # The leader and yield guards' inputs (test_fusion_leader_guard.py, test_fusion_yield_guard.py).
    assert policy.extra_modalities == ("leader", "traffic")
    policy.reset(2)
    rng = np.random.default_rng(2)
    for _ in range(3):
        leaders = np.stack([leader_vector(rng.uniform(5, 40), rng.uniform(-3, 8)) for _ in range(2)])
        traffic = np.stack([traffic_vector(rng.uniform(-30, 30, (4, 4))) for _ in range(2)])
        action = policy.act({**random_obs(rng), "leader": leaders, "traffic": traffic})
        policy.observe(np.zeros(2), np.zeros(2))
        assert action.shape == (2, 2) and np.all(np.abs(action) <= 1)
    assert len(policy.guard_trace) == 3
