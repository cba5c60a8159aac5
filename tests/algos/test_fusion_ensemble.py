"""FUSION ensembles (``ensemble_size > 1``): round-robin training, the averaging policy, members
chosen by calibration, and the preset that ships them."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from fusiondrive.algos import load_policy
from fusiondrive.algos.fusion import FusionAlgorithm, FusionConfig, FusionEnsemblePolicy, FusionPolicy
from fusiondrive.algos.presets import build_config
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.algos.runs import read_run_info
from fusiondrive.algos.trainer import train
from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import recorded_calibration, resolve_target
from fusiondrive.models.optim import scheduled_lr
from fusiondrive.spec import CALIBRATION_FILE
from tests.algos.helpers_fusion import TINY, make_batch, tiny_spec, write_learnable_dataset

# No randomness inside an update (no context dropout, budget slack, dropout or bisimulation
# permutation), so two models fed the same batches from the same weights must stay equal.
DETERMINISTIC = dict(context_dropout=0.0, budget_slack=0.0, use_cbl=False)


def make_ensemble(size: int, steps: int = 40, warmup: int = 8, **overrides) -> FusionAlgorithm:
    torch.manual_seed(0)
    config = FusionConfig(
        modalities=("state", "lidar"),
        context_length=4,
        ensemble_size=size,
        steps=steps,
        warmup_steps=warmup,
        lr_decay="cosine",
        **{**TINY, **overrides},
    )
    return FusionAlgorithm(config, tiny_spec())


def observations(steps: int, batch: int = 2, seed: int = 0) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    shapes = {"state": (batch, 19), "lidar": (batch, 240)}
    steps_obs = []
    for _ in range(steps):
        steps_obs.append({key: rng.normal(size=shape).astype(np.float32) for key, shape in shapes.items()})
    return steps_obs


def rollout(policy, obs: list[dict[str, np.ndarray]]) -> np.ndarray:
    batch = next(iter(obs[0].values())).shape[0]
    policy.reset(batch, cost_budget=0.0)
    actions = []
    for step_obs in obs:
        actions.append(policy.act(step_obs))
        policy.observe(np.ones(batch), np.zeros(batch))
    return np.stack(actions)


def parameters(model) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


def test_each_update_trains_one_member_on_its_own_schedule():
    algo = make_ensemble(3, steps=30, warmup=6)
    assert len({id(m.model) for m in algo.members}) == 3
    first = [p[0] for p in (parameters(m.model) for m in algo.members)]
    assert not torch.equal(first[0], first[1]) and not torch.equal(first[1], first[2])  # own inits
    for step in range(4):
        before = [parameters(m.model) for m in algo.members]
        metrics = algo.update(make_batch(algo.spec, seed=step), step)
        changed = [
            any(not torch.equal(b, a) for b, a in zip(before[k], m.model.parameters(), strict=True))
            for k, m in enumerate(algo.members)
        ]
        assert changed == [k == step % 3 for k in range(3)]
        # Member step // 3 of a 10-update run with 2 warmup updates.
        assert metrics["lr"] == pytest.approx(scheduled_lr(algo.config.lr, step // 3, 2, 10, "cosine"))


def test_a_member_trains_exactly_like_a_lone_model_on_its_batches():
    ensemble = make_ensemble(2, steps=8, warmup=2, **DETERMINISTIC)
    lone = make_ensemble(1, steps=4, warmup=1, **DETERMINISTIC)
    lone.load_state_dict(ensemble.members[0].state_dict())
    batches = [make_batch(ensemble.spec, seed=s) for s in range(8)]
    for step, batch in enumerate(batches):
        ensemble.update(batch, step)
    for step, batch in enumerate(batches[::2]):  # member 0 trained on updates 0, 2, 4, 6
        lone.update(batch, step)
    for a, b in zip(ensemble.members[0].model.parameters(), lone.model.parameters(), strict=True):
        torch.testing.assert_close(a, b)


def test_checkpoints_keep_one_models_layout_and_refuse_another_ensemble_size():
    assert set(make_ensemble(1).state_dict()) == {"model", "opt_theta", "opt_phi"}
    algo = make_ensemble(2)
    for step in range(2):
        algo.update(make_batch(algo.spec, seed=step), step)
    restored = make_ensemble(2)
    restored.load_state_dict(algo.state_dict())
    obs = observations(3)
    np.testing.assert_array_equal(rollout(algo.policy(), obs), rollout(restored.policy(), obs))
    with pytest.raises(UserError, match="2 ensemble member"):
        make_ensemble(3).load_state_dict(algo.state_dict())


def test_identical_members_act_exactly_like_one():
    algo = make_ensemble(3)
    for member in algo.members[1:]:
        member.model.load_state_dict(algo.members[0].model.state_dict())
    policy = algo.policy()
    assert isinstance(policy, FusionEnsemblePolicy)
    obs = observations(6)
    lone = FusionPolicy(algo.members[0].model, algo.config, algo.spec)
    np.testing.assert_allclose(rollout(policy, obs), rollout(lone, obs), atol=1e-6)


def combined(proposals: list[np.ndarray], rule: str) -> np.ndarray:
    """What ``ensemble_action: rule`` executes, written out: the mean, or the mean steering with the
    lowest throttle."""
    stacked = np.stack(proposals)
    if rule == "mean":
        return stacked.mean(axis=0)
    return np.stack([stacked[:, :, 0].mean(axis=0), stacked[:, :, 1].min(axis=0)], axis=-1)


@pytest.mark.parametrize("rule", ["mean", "cautious"])
def test_the_ensemble_executes_its_combined_action_and_every_member_remembers_it(rule):
    algo = make_ensemble(2, ensemble_action=rule)
    policy = algo.policy()
    assert policy.ensemble_action == rule
    obs = observations(2)
    alone = [FusionPolicy(m.model, algo.config, algo.spec) for m in algo.members]
    for member in alone:
        member.reset(2, cost_budget=0.0)
    proposals = [member.act(obs[0]) for member in alone]
    assert (np.abs(proposals[0] - proposals[1]) > 1e-5).all()  # the members disagree on both components
    policy.reset(2, cost_budget=0.0)
    executed = policy.act(obs[0])
    np.testing.assert_allclose(executed, combined(proposals, rule), atol=1e-6)
    if rule == "cautious":
        assert (executed[:, 1] < np.mean(proposals, axis=0)[:, 1]).all()
    zero = torch.zeros(2, 1, dtype=torch.long)
    for member in policy.members:
        expected = member.model.embed_token("action", torch.as_tensor(executed).unsqueeze(1), zero)
        torch.testing.assert_close(member.history[-1][:, -1:], expected)
    policy.observe(np.ones(2), np.zeros(2))
    # The next step is what lone members act once told the executed action.
    second = policy.act(obs[1])
    for member in alone:
        member.executed(executed)
        member.observe(np.ones(2), np.zeros(2))
    np.testing.assert_allclose(second, combined([m.act(obs[1]) for m in alone], rule), atol=1e-6)
    with pytest.raises(RuntimeError, match="between act"):
        alone[0].observe(np.ones(2), np.zeros(2)) or alone[0].executed(executed)


def test_selected_members_act_alone_and_bad_selections_are_user_errors():
    algo = make_ensemble(3)
    obs = observations(4)
    policy = algo.policy()
    policy.select_members([2])
    lone = FusionPolicy(algo.members[2].model, algo.config, algo.spec)
    np.testing.assert_allclose(rollout(policy, obs), rollout(lone, obs), atol=1e-6)
    for bad in ([], [0, 0], [3], [-1]):
        with pytest.raises(UserError, match="member indices"):
            policy.select_members(bad)
    with pytest.raises(UserError, match="single model"):
        make_ensemble(1).policy().select_members([0])


def test_the_cpu_ensemble_preset_is_three_cpu_models():
    entry = get_algorithm("fusion")
    cpu, ensemble = build_config(entry, "cpu"), build_config(entry, "cpu-ensemble")
    size = ensemble.ensemble_size
    assert size == 3 and cpu.ensemble_size == 1
    assert ensemble.steps == size * cpu.steps and ensemble.warmup_steps == size * cpu.warmup_steps
    same = dataclasses.replace(ensemble, ensemble_size=1, steps=cpu.steps, warmup_steps=cpu.warmup_steps)
    assert same == cpu
    assert build_config(get_algorithm("fusion-paper"), "cpu-ensemble").ensemble_size == 1


@pytest.fixture(scope="module")
def ensemble_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ensemble")
    data = write_learnable_dataset(root / "data")
    overrides = dict(TINY, ensemble_size=3, warmup_steps=3)
    run = train("fusion", data, root / "run", steps=9, overrides=overrides, progress=False, threads=1)
    single = train("fusion", data, root / "single", steps=3, overrides=TINY, progress=False, threads=1)
    return run, single


def test_load_policy_acts_with_the_calibrated_members_unless_told_otherwise(ensemble_run):
    run, single = ensemble_run
    policy, _ = load_policy(run)
    assert policy.member_indices == (0, 1, 2)
    calibration = {"cost_budget": 0.5, "members": [0, 2], "screened_members": [2]}
    (run / CALIBRATION_FILE).write_text(json.dumps(calibration))
    try:
        policy, _ = load_policy(run)
        assert policy.member_indices == (0, 2) and policy.default_cost_budget == 0.5
        assert load_policy(run, members=[1])[0].member_indices == (1,)
        assert resolve_target(str(run)).members == [0, 2]
        assert resolve_target(str(run), members=[1]).members == [1]
        # What an evaluation records of the calibration it acted on: whose choice the members are.
        assert recorded_calibration(resolve_target(str(run))) == calibration
    finally:
        (run / CALIBRATION_FILE).unlink()
    assert resolve_target(str(run)).ensemble_action == "cautious"  # the default, recorded by evaluate
    assert resolve_target(str(single)).members is None
    assert resolve_target(str(single)).ensemble_action is None
    with pytest.raises(UserError, match="single model"):
        resolve_target(str(single), members=[0])
    with pytest.raises(UserError, match="member indices"):
        resolve_target(str(run), members=[5])


def test_acting_settings_override_a_trained_run_and_training_settings_are_refused(ensemble_run, tmp_path):
    run, single = ensemble_run
    policy, info = load_policy(single)
    assert info.data_spec.speed_limit_kph == 40.0 and policy.speed_guard_limit is None
    policy, _ = load_policy(single, acting={"speed_guard_margin_kph": 2.0, "budget_frontier": True})
    assert policy.speed_guard_limit == 38.0 and policy.config.budget_frontier
    target = resolve_target(str(single), acting={"speed_guard_margin_kph": 2.0})
    assert target.acting == {"speed_guard_margin_kph": 2.0}
    assert resolve_target(str(single)).acting == {}
    # The leader guard reads an observation the run was not trained on: the env is asked for it.
    assert resolve_target(str(single)).env_config["modalities"] == ["state", "lidar"]
    guarded = resolve_target(str(single), acting={"leader_guard_decel_mps2": 4.0})
    assert guarded.env_config["modalities"] == ["state", "lidar", "leader"]
    ensemble = resolve_target(f"{single},{run}", acting={"leader_guard_decel_mps2": 4.0})
    assert ensemble.env_config["modalities"] == ["state", "lidar", "leader"]
    with pytest.raises(UserError, match="embed_dim: not an acting setting of fusion"):
        load_policy(single, acting={"embed_dim": 8})
    with pytest.raises(UserError, match="is an expert"):
        resolve_target("expert:cautious", acting={"speed_guard_margin_kph": 2.0})
    # A run written before the spec recorded the speed limit takes it from its env config.
    old = tmp_path / "old"
    old.mkdir()
    record = json.loads((single / "run.json").read_text())
    del record["data_spec"]["speed_limit_kph"]
    record["dataset"]["env_config"]["cost"] = {"speed_limit_kph": 35.0}
    (old / "run.json").write_text(json.dumps(record))
    assert read_run_info(old).data_spec.speed_limit_kph == 35.0
