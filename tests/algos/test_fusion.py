"""FUSION model, losses, ablation switches and the online policy (Algorithm 2)."""

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import (
    ACTION_LIKELIHOOD_LIMIT,
    PAPER_SWITCHES,
    FusionAlgorithm,
    FusionConfig,
    FusionPolicy,
)
from fusiondrive.algos.presets import build_config
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.errors import UserError
from fusiondrive.models.distributions import gaussian_nll
from tests.algos.helpers_fusion import TINY, make_batch, tiny_spec, window_batch


def make_algo(modalities=("state", "lidar"), **overrides) -> FusionAlgorithm:
    torch.manual_seed(0)
    config = FusionConfig(modalities=modalities, context_length=4, **{**TINY, **overrides})
    return FusionAlgorithm(config, tiny_spec(modalities))


COMBINATIONS = [c for r in (1, 2, 3) for c in itertools.combinations(("state", "lidar", "bev"), r)]
COMBINATIONS.append(("state", "lidar", "leader"))  # the lane's leader, where a dataset records it


@pytest.mark.parametrize("modalities", COMBINATIONS, ids="+".join)
def test_forward_shapes_and_finite_losses_for_every_modality_combination(modalities):
    algo = make_algo(modalities)
    batch = make_batch(algo.spec, size=2, horizon=4, pad=(2, 0))
    out = algo.model(batch)
    assert out.state_out.shape == (2, 4, 32) and out.action_out.shape == (2, 4, 32)
    assert out.latent.shape == (2, 4, 16)
    losses = algo.compute_losses(batch, with_bisim=True)
    expected = {"act", "rtg", "ctg", "dyn", "bisim", "bisim_target", "total"} | {
        f"dyn_{m}" for m in modalities
    }
    assert set(losses) == expected
    assert all(torch.isfinite(v) for v in losses.values())


def test_each_loss_term_on_a_hand_made_batch():
    algo = make_algo()
    algo.model.eval()
    batch = make_batch(algo.spec, size=3, horizon=4, pad=(1, 0, 3))
    losses = algo.compute_losses(batch, with_bisim=False)
    out = algo.model(batch)
    mask = batch.mask
    # L_act: tanh-Gaussian NLL of the data actions (pulled just inside +-1, where the density is
    # finite) at the state tokens, over real steps only.
    policy = algo.model.policy(out, batch)
    nll_act = -policy.log_prob(batch.actions.clamp(-ACTION_LIKELIHOOD_LIMIT, ACTION_LIKELIHOOD_LIMIT))
    torch.testing.assert_close(losses["act"], nll_act[mask].mean(), rtol=1e-4, atol=1e-4)
    # L_rtg / L_ctg: Gaussian NLL of next_rtg / next_ctg from the action tokens.
    for key, head, target in (
        ("rtg", algo.model.rtg_head, batch.next_rtg),
        ("ctg", algo.model.ctg_head, batch.next_ctg),
    ):
        mean, log_std = head(out.action_out)
        nll = gaussian_nll(mean, log_std, target.unsqueeze(-1))
        torch.testing.assert_close(losses[key], nll[mask].mean())
    # L_dyn: per component, per-dimension NLL of the normalized NEXT observation (not the current one).
    terms = []
    next_normalized = algo.model.normalizer({m: batch.next_obs[m] for m in ("state", "lidar")})
    for m in ("state", "lidar"):
        mean, log_std = algo.model.dynamics_heads[m](out.action_out)
        target = next_normalized[m]
        nll = gaussian_nll(mean, log_std, target) / target.shape[-1]
        torch.testing.assert_close(losses[f"dyn_{m}"], nll[mask].mean())
        terms.append(nll[mask].mean())
    torch.testing.assert_close(losses["dyn"], torch.stack(terms).mean())
    cfg = algo.config
    total = (
        cfg.w_act * losses["act"]
        + cfg.w_rtg * losses["rtg"]
        + cfg.w_ctg * losses["ctg"]
        + cfg.w_dyn * losses["dyn"]
    )
    torch.testing.assert_close(losses["total"], total)


def test_padding_does_not_change_any_loss():
    algo = make_algo()
    algo.model.eval()
    batch = make_batch(algo.spec, size=2, horizon=4, pad=(2, 1))

    def scramble(values):  # padding positions only
        values = values.clone()
        values[~batch.mask] = 5.0
        return values

    noisy = dataclasses.replace(
        batch,
        obs={m: scramble(v) for m, v in batch.obs.items()},
        next_obs={"state": scramble(batch.next_obs["state"]), "lidar": batch.next_obs["lidar"]},
        **{k: scramble(getattr(batch, k)) for k in ("actions", "rtg", "ctg", "next_rtg", "rewards")},
    )
    a = algo.compute_losses(batch, with_bisim=False)
    b = algo.compute_losses(noisy, with_bisim=False)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-5)


def test_policy_never_sees_its_own_action_but_critics_do():
    algo = make_algo()
    algo.model.eval()
    batch = make_batch(algo.spec, size=2, horizon=4)
    changed = dataclasses.replace(batch, actions=batch.actions.clone())
    changed.actions[:, 2] = -changed.actions[:, 2]
    out, out_changed = algo.model(batch), algo.model(changed)
    torch.testing.assert_close(out.state_out[:, :3], out_changed.state_out[:, :3])  # a_2 unseen up to s_2
    assert not torch.allclose(out.action_out[:, 2], out_changed.action_out[:, 2])  # critic at a_2 sees a_2
    # The next state never leaks into the current step's predictions.
    later = dataclasses.replace(batch, obs={**batch.obs, "state": batch.obs["state"].clone()})
    later.obs["state"][:, 3] += 3.0
    torch.testing.assert_close(algo.model(later).action_out[:, :3], out.action_out[:, :3])


@pytest.mark.parametrize(
    ("name", "absent"),
    [
        ("fusion-no-cbl", {"bisim", "bisim_target"}),
        ("fusion-no-cewm", {"rtg", "ctg", "dyn", "dyn_state", "dyn_lidar"}),
    ],
)
def test_ablation_switches_remove_their_terms(name, absent):
    entry = get_algorithm(name)
    config = dataclasses.replace(build_config(entry, "quick"), **TINY, context_length=4)
    torch.manual_seed(0)
    algo = entry.cls(config, tiny_spec())
    batch = make_batch(algo.spec, size=3, horizon=4)
    metrics = algo.update(batch, step=0)
    keys = {k.removeprefix("loss/") for k in metrics if k.startswith("loss/")}
    assert not keys & absent
    assert "act" in keys
    if name == "fusion-no-cewm":
        assert not hasattr(algo.model, "rtg_head") and not hasattr(algo.model, "dynamics_heads")
        # Only the BC term (plus the CBL regularizer, which its own ablation removes) remains.
        losses = algo.compute_losses(batch, with_bisim=False)
        torch.testing.assert_close(losses["total"], losses["act"])


def test_fusion_short_and_full_differ_only_in_context():
    short = build_config(get_algorithm("fusion-short"), "quick")
    full = build_config(get_algorithm("fusion"), "quick")
    assert short.context_length == 5 and full.context_length == 20
    assert dataclasses.replace(short, context_length=20) == full


def test_bisim_updates_only_phi_and_parameter_groups_are_disjoint():
    algo = make_algo()
    phi = {id(p) for p in algo.model.encoder_parameters()}
    theta = {id(p) for p in algo.model.transformer_parameters()}
    assert phi and theta and not phi & theta
    assert phi | theta == {id(p) for p in algo.model.parameters()}
    batch = make_batch(algo.spec, size=3, horizon=4)
    algo.model.eval()

    def grads(with_bisim):
        algo.model.zero_grad()
        torch.manual_seed(1)
        algo.compute_losses(batch, with_bisim)["total"].backward()
        return {id(p): p.grad.clone() for p in algo.model.parameters() if p.grad is not None}

    without, with_ = grads(False), grads(True)
    for pid in theta & without.keys():
        torch.testing.assert_close(with_[pid], without[pid])  # transformer/heads untouched by CBL
    assert any(not torch.allclose(with_[pid], without[pid]) for pid in phi)


def test_update_changes_weights_and_reports_lr():
    algo = make_algo()
    before = [p.detach().clone() for p in algo.model.parameters()]
    metrics = algo.update(make_batch(algo.spec), step=0)
    assert metrics["lr"] == pytest.approx(algo.config.lr / algo.config.warmup_steps)
    assert any(not torch.equal(b, p) for b, p in zip(before, algo.model.parameters(), strict=True))


def test_bad_config_is_a_user_error():
    with pytest.raises(UserError, match="token_update"):
        FusionConfig(token_update="sometimes")
    with pytest.raises(UserError, match="needs use_cewm"):
        FusionConfig(use_cewm=False, token_update="fusion")
    with pytest.raises(UserError, match="ensemble_action"):
        FusionConfig(ensemble_action="median")


# -- Algorithm 2 -----------------------------------------------------------------------------------
def scripted_policy(token_update: str, rtg_hat: float, ctg_hat: float) -> FusionPolicy:
    algo = make_algo(reward_scale=1.0, cost_scale=1.0, token_update=token_update)
    with torch.no_grad():  # critics that always predict the constants rtg_hat / ctg_hat
        for head, value in ((algo.model.rtg_head, rtg_hat), (algo.model.ctg_head, ctg_hat)):
            head.linear.weight.zero_()
            head.linear.bias[0] = value
    return algo.policy()


def run_script(policy, rewards, costs, batch=1, **reset):
    policy.reset(batch, **reset)
    rng = np.random.default_rng(0)
    for r, c in zip(rewards, costs, strict=True):
        policy.act(
            {"state": rng.random((batch, 19), np.float32), "lidar": rng.random((batch, 240), np.float32)}
        )
        policy.observe(np.full(batch, r), np.full(batch, c))
    policy.act({"state": rng.random((batch, 19), np.float32), "lidar": rng.random((batch, 240), np.float32)})
    return np.array(policy.rtg_trace)[:, 0], np.array(policy.ctg_trace)[:, 0]


def test_algorithm2_token_update_on_a_scripted_sequence():
    policy = scripted_policy("fusion", rtg_hat=5.0, ctg_hat=0.7)
    rtg, ctg = run_script(policy, rewards=[2, 4, 1], costs=[0, 0.5, 0.5], target_return=10, cost_budget=1)
    # R_{t+1} = max(R_hat, R_t - r_t); C_{t+1} = max(0, min(C_hat, C_t - c_t))
    np.testing.assert_allclose(rtg, [10, 8, 5, 5], atol=1e-5)
    np.testing.assert_allclose(ctg, [1, 0.7, 0.2, 0], atol=1e-5)


def test_plain_dt_decrement_switch():
    policy = scripted_policy("dt", rtg_hat=5.0, ctg_hat=0.7)
    rtg, ctg = run_script(policy, rewards=[2, 4, 1], costs=[0, 0.5, 0.5], target_return=10, cost_budget=1)
    np.testing.assert_allclose(rtg, [10, 8, 4, 3], atol=1e-5)
    np.testing.assert_allclose(ctg, [1, 1, 0.5, 0], atol=1e-5)


def test_recipe_decrements_tokens_and_the_paper_keeps_algorithm2():
    assert not make_algo().policy().use_critics  # the recipe: the plain decrement
    paper = make_algo(**PAPER_SWITCHES).policy()
    assert paper.use_critics  # fusion-paper: Algorithm 2's max/min with the critics


class _Road:
    def __init__(self, road):
        self.road = road


def test_default_targets_are_documented_values():
    algo = make_algo()
    algo.spec.episode_outcomes = {
        "straight": [[0.0, 10.0], [0.5, 20.0], [0.9, 30.0], [5.0, 90.0]],
        "curve": [[3.0, 50.0], [4.0, 60.0], [8.0, 70.0]],
    }
    policy = algo.policy()
    policy.reset(2, envs=[_Road("straight"), _Road("curve")])
    assert policy.default_cost_budget == 1.0  # kappa
    # R0: the median (quantile 0.5) of the returns of that road's episodes within the budget C0 = kappa ...
    assert policy.target_returns[0] == pytest.approx(np.quantile([10.0, 20.0, 30.0], 0.5))
    # ... and, where no episode is within it, of the cheapest tenth of that road's episodes.
    assert policy.target_returns[1] == pytest.approx(50.0)
    assert policy.rtg[0, 0].item() == pytest.approx(policy.target_returns[0] * algo.config.reward_scale)
    policy.reset(1, cost_budget=10.0, envs=[_Road("straight")])
    assert policy.target_returns[0] == pytest.approx(np.quantile([10.0, 20.0, 30.0, 90.0], 0.5))
    # The paper's rule: the dataset's best episode return, whatever the budget.
    paper = make_algo(target_return_quantile=None).policy()
    paper.reset(2)
    np.testing.assert_allclose(paper.target_returns, tiny_spec().max_episode_return)


def test_budget_frontier_asks_for_the_smallest_budget_that_buys_the_best_data_return():
    algo = make_algo(budget_frontier=True)
    algo.spec.episode_outcomes = {
        # Return falls with cost (as with the IDM drivers): no budget above 0 buys more.
        "straight": [[0.0, 170.0], [0.1, 168.0], [1.0, 150.0], [5.0, 130.0]],
        # Return rises with cost up to 2, then no more.
        "curve": [[0.0, 100.0], [1.0, 150.0], [2.0, 200.0], [6.0, 120.0]],
    }
    policy = algo.policy()
    policy.reset(2, cost_budget=5.0, envs=[_Road("straight"), _Road("curve")])
    np.testing.assert_allclose(policy.cost_budgets, [0.0, 2.0])
    np.testing.assert_allclose(policy.ctg[:, 0].numpy(), np.array([0.0, 2.0]) * algo.config.cost_scale)
    # R0 is the data target return at the frontier's budget, not at the requested one.
    assert policy.target_returns[0] == pytest.approx(170.0)
    assert policy.target_returns[1] == pytest.approx(np.quantile([100.0, 150.0, 200.0], 0.5))
    policy.reset(1, cost_budget=1.5, envs=[_Road("curve")])
    assert policy.cost_budgets[0] == pytest.approx(1.0)  # 1.5 buys no more than 1 does
    # Off (the default): the C token starts at the requested budget.
    plain = make_algo().policy()
    plain.reset(1, cost_budget=5.0, envs=[_Road("straight")])
    assert plain.cost_budgets[0] == 5.0


def test_action_likelihood_switch_fits_the_action_or_its_pre_tanh_value():
    batch = make_batch(tiny_spec(("state", "lidar")), size=4, horizon=4, pad=(2,))
    batch.actions[..., 1] = 1.0  # a saturated throttle, as the IDM drivers' full acceleration
    losses = {}
    for likelihood in ("pre-tanh", "action"):
        algo = make_algo(action_likelihood=likelihood, use_cewm=False, use_cbl=False)
        algo.model.eval()
        out = algo.model(batch)
        policy = algo.model.policy(out, batch)
        losses[likelihood] = algo.compute_losses(batch, with_bisim=False)["act"]
        value = batch.actions.clamp(-ACTION_LIKELIHOOD_LIMIT, ACTION_LIKELIHOOD_LIMIT)
        if likelihood == "action":
            value = batch.actions
        expected = -policy.log_prob(value)
        assert losses[likelihood].item() == pytest.approx(expected[batch.mask].mean().item(), rel=1e-5)
    # Same weights (same seed), different measure of the error: the pre-tanh one sits at atanh(0.999).
    assert losses["pre-tanh"].item() != pytest.approx(losses["action"].item())
    with pytest.raises(UserError, match="action_likelihood"):
        make_algo(action_likelihood="logit")


def test_imitate_below_cost_drops_only_the_costly_windows_from_the_action_loss():
    batch = make_batch(tiny_spec(("state", "lidar")), size=4, horizon=4)
    batch = dataclasses.replace(batch, episode_cost=torch.tensor([0.0, 0.5, 1.0, 7.0]))
    plain = make_algo(use_cbl=False)
    picky = make_algo(use_cbl=False, imitate_below_cost=1.0)  # same seed: the same weights
    for algo in (plain, picky):
        algo.model.eval()
    every, kept = plain.compute_losses(batch, False), picky.compute_losses(batch, False)
    # The world-model terms see every window; the action term only the two cheap episodes'.
    for term in ("rtg", "ctg", "dyn"):
        assert kept[term].item() == pytest.approx(every[term].item())
    cheap = dataclasses.replace(batch, mask=batch.mask & torch.tensor([True, True, False, False])[:, None])
    assert kept["act"].item() == pytest.approx(plain.compute_losses(cheap, False)["act"].item(), rel=1e-5)
    assert kept["act"].item() != pytest.approx(every["act"].item())
    with pytest.raises(UserError, match="imitate_below_cost"):
        make_algo(imitate_below_cost=0.0)


def test_imitate_levels_drops_the_other_drivers_windows_from_the_action_loss():
    batch = make_batch(tiny_spec(("state", "lidar")), size=4, horizon=4)
    # Windows 0 and 2 come from episodes of an imitated level (what the sampler's flag says).
    batch = dataclasses.replace(
        batch, episode_cost=torch.zeros(4), episode_imitated=torch.tensor([1.0, 0.0, 1.0, 0.0])
    )
    plain = make_algo(use_cbl=False)
    picky = make_algo(use_cbl=False, imitate_levels=("cautious", "normal"))  # same seed: same weights
    for algo in (plain, picky):
        algo.model.eval()
    every, kept = plain.compute_losses(batch, False), picky.compute_losses(batch, False)
    for term in ("rtg", "ctg", "dyn"):  # the world model still learns from every window
        assert kept[term].item() == pytest.approx(every[term].item())
    chosen = dataclasses.replace(batch, mask=batch.mask & torch.tensor([True, False, True, False])[:, None])
    assert kept["act"].item() == pytest.approx(plain.compute_losses(chosen, False)["act"].item(), rel=1e-5)
    assert kept["act"].item() != pytest.approx(every["act"].item())
    # With imitate_below_cost too, a window must pass both: only window 0 is cheap and imitated.
    both = make_algo(use_cbl=False, imitate_levels=("cautious",), imitate_below_cost=1.0)
    both.model.eval()
    costly = dataclasses.replace(batch, episode_cost=torch.tensor([0.0, 0.0, 5.0, 0.0]))
    first = dataclasses.replace(batch, mask=batch.mask & torch.tensor([True, False, False, False])[:, None])
    assert both.compute_losses(costly, False)["act"].item() == pytest.approx(
        plain.compute_losses(first, False)["act"].item(), rel=1e-5
    )
    # A batch with no flags (hand-made, no sampler behind it) is refused, not silently imitated.
    with pytest.raises(ValueError, match="episode_imitated"):
        picky.compute_losses(dataclasses.replace(batch, episode_imitated=None), False)
    for bad in ((), ("cautious", "cautious")):
        with pytest.raises(UserError, match="imitate_levels"):
            make_algo(imitate_levels=bad)


def test_pace_input_conditions_the_policy_in_training_and_online():
    algo = make_algo(use_cbl=False, pace_input=True, pace_kph=25.0)
    model = algo.model.eval()
    batch = make_batch(algo.spec, size=3, horizon=4)
    slow = dataclasses.replace(batch, episode_pace_kph=torch.full((3,), 25.0))
    fast = dataclasses.replace(batch, episode_pace_kph=torch.full((3,), 45.0))
    mode = {name: model.policy(model(b), b).mode() for name, b in (("slow", slow), ("fast", fast))}
    assert not torch.allclose(mode["slow"], mode["fast"])  # the pace is read: another pace, another action
    # Online, told pace_kph, the first action is the training forward of (C_0, R_0, s_0) at that pace.
    rng = np.random.default_rng(4)
    obs = {"state": rng.normal(size=(3, 19)).astype(np.float32), "lidar": rng.random((3, 240), np.float32)}
    first_actions = {}
    for pace in (25.0, 45.0):
        algo.config = dataclasses.replace(algo.config, pace_kph=pace)
        policy = algo.policy()
        policy.reset(3, target_return=20.0, cost_budget=0.0)
        first_actions[pace] = policy.act(obs)
        first = _window_batch(policy, [obs], [first_actions[pace]], 0, 1)
        first = dataclasses.replace(first, episode_pace_kph=torch.full((3,), pace))
        expected = model.policy(model(first), first).mode()[:, -1]
        np.testing.assert_allclose(first_actions[pace], expected.detach().numpy(), atol=1e-5)
    assert not np.allclose(first_actions[25.0], first_actions[45.0])
    # A window without its episode's pace is refused, not read as some default.
    with pytest.raises(ValueError, match="episode_pace_kph"):
        algo.compute_losses(batch, False)
    with pytest.raises(UserError, match="pace_input needs pace_kph"):
        make_algo(pace_input=True)
    with pytest.raises(UserError, match="pace_kph is read only with pace_input"):
        make_algo(pace_kph=25.0)


def _window_batch(policy, obs_list, actions, start, end):
    """The training-style batch of steps start..end-1 with the tokens the policy used."""
    cfg = policy.config
    sl = slice(start, end)
    return window_batch(
        mask=torch.ones(len(actions[0]), end - start, dtype=torch.bool),
        obs={m: torch.as_tensor(np.stack([o[m] for o in obs_list[sl]], 1)) for m in ("state", "lidar")},
        actions=torch.as_tensor(np.stack(actions[sl], 1)),
        rtg=torch.as_tensor(np.stack(policy.rtg_trace[sl], 1) * cfg.reward_scale, dtype=torch.float32),
        ctg=torch.as_tensor(np.stack(policy.ctg_trace[sl], 1) * cfg.cost_scale, dtype=torch.float32),
        timesteps=torch.arange(start, end).repeat(len(actions[0]), 1),
    )


# "dt": the history and the current step go through the transformer in one pass; "fusion": the
# critics read the history first, then the current step runs against its keys/values.
@pytest.mark.parametrize("token_update", ["dt", "fusion"])
def test_first_action_comes_from_the_true_initial_context_and_later_ones_match_training_windows(
    token_update,
):
    algo = make_algo(token_update=token_update)
    policy = algo.policy()
    assert policy.use_critics == (token_update == "fusion")
    horizon = algo.config.context_length
    policy.reset(2, target_return=20.0, cost_budget=1.0)
    rng = np.random.default_rng(3)
    obs_list, actions = [], []
    for _ in range(7):
        obs = {
            "state": rng.normal(size=(2, 19)).astype(np.float32),
            "lidar": rng.random((2, 240), np.float32),
        }
        obs_list.append(obs)
        actions.append(policy.act(obs))
        policy.observe(rng.random(2), rng.random(2) * 0.1)
    model = algo.model.eval()
    # t = 0: the window is exactly (C_0, R_0, s_0) -- no padding and no zero-filled steps.
    first = _window_batch(policy, obs_list, actions, 0, 1)
    expected = model.policy(model(first), first).mode()[:, -1]
    np.testing.assert_allclose(actions[0], expected.detach().numpy(), atol=1e-5)
    assert policy.rtg_trace[0][0] == pytest.approx(20.0) and policy.ctg_trace[0][0] == pytest.approx(1.0)
    # Same as the left-padded training window of length H ending at step 0.
    padded = make_batch(algo.spec, size=2, horizon=horizon, pad=(horizon - 1, horizon - 1))
    for m, value in first.obs.items():
        padded.obs[m][:, -1:] = value
    for key in ("actions", "rtg", "ctg", "timesteps", "mask"):
        getattr(padded, key)[:, -1:] = getattr(first, key)
    torch.testing.assert_close(model.policy(model(padded), padded).mode()[:, -1], expected, atol=1e-5, rtol=0)
    # t = 6 >= H: the action equals the training forward of the last H steps.
    window = _window_batch(policy, obs_list, actions, 7 - horizon, 7)
    expected_last = model.policy(model(window), window).mode()[:, -1]
    np.testing.assert_allclose(actions[-1], expected_last.detach().numpy(), atol=1e-5)


def test_batched_policy_equals_one_env_at_a_time():
    algo = make_algo()
    rng = np.random.default_rng(0)
    obs = [
        {"state": rng.normal(size=(3, 19)).astype(np.float32), "lidar": rng.random((3, 240), np.float32)}
        for _ in range(5)
    ]
    rewards = rng.random((5, 3))
    batched = algo.policy()
    batched.reset(3)
    out = []
    for t in range(5):
        out.append(batched.act(obs[t]))
        batched.observe(rewards[t], np.zeros(3))
    for env in range(3):
        single = algo.policy()
        single.reset(1)
        for t in range(5):
            action = single.act({k: v[env : env + 1] for k, v in obs[t].items()})
            single.observe(rewards[t, env : env + 1], np.zeros(1))
            np.testing.assert_allclose(action[0], out[t][env], atol=1e-5)


def test_policy_requires_observe_between_actions():
    policy = make_algo().policy()
    policy.reset(1)
    obs = {"state": np.zeros((1, 19), np.float32), "lidar": np.zeros((1, 240), np.float32)}
    action = policy.act(obs)
    assert action.shape == (1, 2) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
    with pytest.raises(RuntimeError, match="observe"):
        policy.act(obs)
    policy.reset(1)
    with pytest.raises(ValueError, match="lidar"):
        policy.act({"state": obs["state"]})


def test_attention_maps_shape():
    algo = make_algo()
    maps = algo.attention_maps(make_batch(algo.spec, size=2, horizon=4, pad=(1, 0)))
    assert len(maps) == 2
    assert maps[0].shape == (2, 2, 16, 16)  # [B, heads, 4 tokens x H, same]
    np.testing.assert_allclose(maps[1].sum(-1), 1.0, atol=1e-5)


def test_policy_acts_with_every_modality_including_bev():
    algo = make_algo(("state", "lidar", "bev"))
    policy = algo.policy()
    policy.reset(2)
    rng = np.random.default_rng(0)
    for _ in range(6):  # past H = 4, so the context slides
        obs = {
            "state": rng.normal(size=(2, 19)).astype(np.float32),
            "lidar": rng.random((2, 240), np.float32),
            "bev": rng.integers(0, 256, (2, 84, 84, 5), dtype=np.uint8),
        }
        action = policy.act(obs)
        policy.observe(np.ones(2), np.zeros(2))
        assert action.shape == (2, 2) and np.all(np.isfinite(action))
    assert len(policy.history) == algo.config.context_length - 1


def test_bev_dynamics_target_is_the_stop_gradient_feature_of_the_next_frame():
    algo = make_algo(("state", "bev"))
    batch = make_batch(algo.spec, size=2, horizon=4, pad=(1, 0))  # the sampler's contiguous windows
    real = batch.mask
    inside = real[:, :-1]  # real steps with a real next step in the window
    assert torch.equal(batch.next_obs["bev"][:, :-1][inside], batch.obs["bev"][:, 1:][inside])
    out = algo.model(batch)
    targets, _ = algo.model.dynamics_targets(batch, out)
    frames = algo.model.normalizer.forward_some({"bev": batch.next_obs["bev"].flatten(0, 1)})["bev"]
    expected = algo.model.encoder.encoders["bev"](frames).view(2, 4, -1)
    torch.testing.assert_close(targets["bev"][real], expected[real], rtol=1e-4, atol=1e-5)
    assert not targets["bev"].requires_grad
    # A left-padded sampler window takes the fast path: only the last step's next frame (B images,
    # not B x H) is encoded for the targets.
    encoder = algo.model.encoder.encoders["bev"]
    encoded: list[int] = []
    hook = encoder.register_forward_hook(lambda module, args, output: encoded.append(args[0].shape[0]))
    algo.model.dynamics_targets(batch, out)
    hook.remove()
    assert encoded == [2]
    # A batch that is not a contiguous window takes the full path and is still right.
    batch.next_obs["bev"][0, 1] = 0
    targets, _ = algo.model.dynamics_targets(batch, algo.model(batch))
    frames = algo.model.normalizer.forward_some({"bev": batch.next_obs["bev"].flatten(0, 1)})["bev"]
    expected = algo.model.encoder.encoders["bev"](frames).view(2, 4, -1)
    torch.testing.assert_close(targets["bev"], expected, rtol=1e-4, atol=1e-5)
