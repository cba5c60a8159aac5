"""CDT's OSRL recipe: sampling weights, Pareto relabelling of both tokens, cost transform, budget."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from fusiondrive.algos.cdt import (
    CDT,
    CDTConfig,
    cost_tokens,
    data_target_return,
    dataset_outcomes,
    frontier_return,
    pareto_frontier,
)
from fusiondrive.errors import UserError
from fusiondrive.spec import DataSpec
from tests.algos.helpers_baselines import TINY_CONFIGS
from tests.algos.helpers_fusion import window_batch

# The baselines' tiny CDT, with a shorter context, a faster lr and state only.
TINY = {**TINY_CONFIGS["cdt"], "lr": 3e-3, "context_length": 3, "modalities": ("state",)}

# Two roads; per episode (cost, return).
COSTS = np.array([0.0, 0.5, 2.0, 4.0, 12.0, 0.0, 1.0, 3.0, 3.0])
RETURNS = np.array([10.0, 30.0, 25.0, 60.0, 90.0, 5.0, 20.0, 40.0, 15.0])
ROADS = np.array([b"straight"] * 5 + [b"curve"] * 4)
LENGTHS = np.array([40, 90, 60, 200, 300, 30, 70, 150, 80])


def _dataset(lengths=LENGTHS):
    return SimpleNamespace(
        episode_costs=COSTS, episode_returns=RETURNS, episode_roads=ROADS, episode_lengths=lengths
    )


def _spec(state_dim: int = 4) -> DataSpec:
    outcomes, _ = dataset_outcomes(_dataset())
    return DataSpec(
        modalities=("state",),
        obs_shapes={"state": (state_dim,)},
        obs_mean={"state": np.zeros(state_dim, np.float32)},
        obs_std={"state": np.ones(state_dim, np.float32)},
        horizon=50,
        max_episode_return=float(RETURNS.max()),
        max_episode_cost=float(COSTS.max()),
        episode_outcomes=outcomes,
    )


def test_frontier_is_the_upper_envelope():
    front_c, front_r = pareto_frontier(COSTS[:5], RETURNS[:5])
    np.testing.assert_array_equal(front_c, [0.0, 0.5, 4.0, 12.0])
    np.testing.assert_array_equal(front_r, [10.0, 30.0, 60.0, 90.0])
    np.testing.assert_array_equal(frontier_return(front_c, front_r, [0.2, 3.9, 100.0]), [10.0, 30.0, 90.0])
    assert frontier_return(front_c, front_r, -1.0) == -np.inf


def test_sample_weights_are_max_zero_cmax_minus_cost():
    config = CDTConfig(**TINY, c_max=3.5, augment_prob=0.0)
    episodes = np.arange(len(COSTS))
    weights = CDT.sample_weights(_dataset(), config, episodes)
    np.testing.assert_allclose(weights, np.maximum(0.0, 3.5 - COSTS))
    assert weights[4] == 0.0  # no floor: an episode costing >= c_max is never drawn as itself
    # A subset keeps its own episodes' weights, in the order given.
    np.testing.assert_allclose(CDT.sample_weights(_dataset(), config, np.array([7, 1])), [0.5, 3.0])
    with pytest.raises(UserError, match="c_max"):
        CDT.sample_weights(_dataset(), CDTConfig(**TINY, c_max=3.5, augment_prob=0.0), np.array([4]))


def test_relabelled_copies_add_augment_prob_of_the_mass():
    config = CDTConfig(**TINY, c_max=20.0, augment_prob=0.2)
    equal = np.full(len(COSTS), 100)
    weights = CDT.sample_weights(_dataset(equal), config, np.arange(len(COSTS)))
    base = np.maximum(0.0, 20.0 - COSTS)
    assert np.all(weights >= base - 1e-12)
    # Equal lengths: the copies hold augment_prob of the mass, no rescaling needed.
    assert (weights - base).sum() / weights.sum() == pytest.approx(0.2)
    # Unequal lengths: episodes without copies keep the formula; those with copies share one factor.
    scaled = CDT.sample_weights(_dataset(), config, np.arange(len(COSTS)))
    attached = ~np.isclose(weights, base)
    np.testing.assert_allclose(scaled[~attached], base[~attached])
    ratio = scaled[attached] / weights[attached]
    np.testing.assert_allclose(ratio, ratio[0])


def _relabel_everything(algo: CDT) -> None:
    tensors = algo.relabel_tensors
    tensors["probability"] = (tensors["count"] > 0).float()


def test_relabelled_windows_lie_above_the_frontier_with_a_real_trajectory_within_the_cost():
    config = CDTConfig(**TINY, c_max=20.0, reward_scale=0.1, cost_scale=2.0, relabel_targets=64)
    spec = _spec()
    algo = CDT(config, spec)
    _relabel_everything(algo)
    table = algo.relabel
    # Every target lies on/above its road's frontier and its episode meets the target cost.
    for i in range(len(table.roads)):
        rows = table.rows[table.road_of == i]
        front_c, front_r = pareto_frontier(rows[:, 0], rows[:, 1])
        mine = table.road_of[table.target_row] == i
        assert mine.any()
        assert np.all(table.target_return[mine] >= frontier_return(front_c, front_r, table.target_cost[mine]))
        assert np.all(table.rows[table.target_row[mine], 0] <= table.target_cost[mine])
    # Windows of every episode (the last two positions real, the first padding).
    attached = np.flatnonzero(table.targets_per_row > 0)
    size, horizon = 64, 3
    pick = np.resize(attached, size)
    mask = torch.tensor([[False, True, True]] * size)
    rtg = torch.rand(size, horizon) * mask
    ctg = torch.rand(size, horizon) * mask
    batch = window_batch(
        mask,
        {"state": torch.zeros(size, horizon, 4)},
        rtg=rtg,
        ctg=ctg,
        episode_cost=torch.tensor(table.rows[pick, 0], dtype=torch.float32),
        episode_return=torch.tensor(table.rows[pick, 1], dtype=torch.float32),
    )
    new_rtg, new_ctg, relabelled = algo.relabel_batch(batch)
    assert relabelled.all()
    d_return = (new_rtg - rtg) / config.reward_scale
    d_cost = (new_ctg - ctg) / config.cost_scale
    # Both token sequences shift by one constant over the real steps; padding is untouched.
    assert torch.all(d_return[:, 0] == 0) and torch.all(d_cost[:, 0] == 0)
    torch.testing.assert_close(d_return[:, 1], d_return[:, 2])
    torch.testing.assert_close(d_cost[:, 1], d_cost[:, 2])
    target_return = batch.episode_return + d_return[:, 2]
    target_cost = batch.episode_cost + d_cost[:, 2]
    assert torch.all(d_cost[:, 2] >= -1e-4)  # the real trajectory costs <= the target cost
    # The implied target is one of the real episode's attached targets.
    for k in range(size):
        mine = table.target_row == pick[k]
        gap = np.abs(table.target_cost[mine] - float(target_cost[k])) + np.abs(
            table.target_return[mine] - float(target_return[k])
        )
        assert gap.min() < 1e-3


def test_relabel_rate_is_about_augment_prob_under_the_sampling_weights():
    config = CDTConfig(**TINY, c_max=20.0, augment_prob=0.2)
    algo = CDT(config, _spec())
    for episodes in (np.arange(len(COSTS)), np.array([0, 1, 3, 4, 6, 7])):
        weights = CDT.sample_weights(_dataset(), config, episodes)
        _, row_of = dataset_outcomes(_dataset())
        probability = algo.relabel_tensors["probability"].numpy()[row_of[episodes]]
        # Steps are drawn with their episode's weight: the share of relabelled windows.
        mass = weights * LENGTHS[episodes]
        assert (mass * probability).sum() / mass.sum() == pytest.approx(0.2, rel=1e-5)


def test_cost_token_transform():
    ctg = torch.tensor([[0.0, 1.5, 3.0]])
    reversed_config = CDTConfig(**TINY, cost_token="reversed", cost_offset=10.0, cost_scale=2.0)
    torch.testing.assert_close(cost_tokens(ctg, reversed_config), 20.0 - ctg)
    torch.testing.assert_close(cost_tokens(ctg, CDTConfig(**TINY, cost_token="remaining")), ctg)
    with pytest.raises(UserError):
        CDTConfig(**TINY, cost_token="inverse")


def test_log1p_token_transform_is_what_both_token_embeddings_read():
    """``token_transform: log1p``: the R and C embeddings (and cat_cost_feat's copy) read
    ``sign(x) log1p(|x|)`` of the tokens; ``linear`` (OSRL's) reads them as they are."""
    torch.manual_seed(0)
    algo = CDT(CDTConfig(**{**TINY, "dropout": 0.0}, token_transform="log1p"), _spec())
    model = algo.model
    width = model.embed["ctg"].out_features
    size, horizon = 2, algo.config.context_length
    mask = torch.ones(size, horizon, dtype=torch.bool)
    ctg = torch.tensor([[0.0] * horizon, [3.0] * horizon])
    rtg = torch.tensor([[-0.5] * horizon, [2.0] * horizon])
    latent = model.encode({"state": torch.randn(size, horizon, 4)})
    inputs = (latent, torch.zeros(size, horizon, 2), torch.arange(horizon).repeat(size, 1), mask)
    features, _, _ = model(rtg, ctg, *inputs)
    logged = model.embed["ctg"](torch.log1p(ctg).unsqueeze(-1))
    torch.testing.assert_close(features[..., width:], logged)
    # The same weights read the transformed tokens as a linear model would read pre-transformed ones.
    model.token_transform = "linear"
    pre, _, _ = model(torch.sign(rtg) * torch.log1p(rtg.abs()), torch.log1p(ctg), *inputs)
    torch.testing.assert_close(pre, features)
    assert not torch.allclose(model(rtg, ctg, *inputs)[0], features)
    with pytest.raises(UserError, match="token_transform"):
        CDTConfig(**TINY, token_transform="sqrt")


def test_default_return_target_is_on_the_frontier_at_the_budget():
    spec = _spec()
    assert data_target_return(spec, 1.0, "straight") == 30.0
    assert data_target_return(spec, 3.0, "curve") == 40.0
    assert data_target_return(spec, -1.0, "curve") == 5.0  # below every cost: the cheapest
    assert data_target_return(spec, 1.0, None) == 30.0  # all roads
    policy = CDT(CDTConfig(**TINY), spec).policy()
    policy.reset(2, cost_budget=4.0, envs=[SimpleNamespace(road="straight"), SimpleNamespace(road="curve")])
    assert policy.target_returns == [60.0, 40.0]


def test_budget_changes_the_first_action():
    """Tiny learnable data: the same states, action +0.5 when the budget is 3, -0.5 when it is 0."""
    torch.manual_seed(0)
    config = CDTConfig(**TINY, cost_token="reversed", cost_offset=4.0, augment_prob=0.0)
    spec = _spec()
    algo = CDT(config, spec)
    size, horizon = 32, config.context_length
    mask = torch.tensor([[False, False, True]] * size)
    for step in range(150):
        state = torch.randn(size, horizon, 4) * mask[..., None]
        budget = (torch.arange(size) % 2 * 3.0)[:, None].expand(size, horizon) * mask
        actions = torch.where(budget > 0, 0.5, -0.5)[..., None].expand(size, horizon, 2) * mask[..., None]
        batch = window_batch(
            mask,
            {"state": state},
            actions=actions,
            rtg=torch.full((size, horizon), 0.2) * mask,
            ctg=budget,
            timesteps=torch.zeros(size, horizon, dtype=torch.long),
        )
        algo.update(batch, step)
    policy = algo.policy()
    obs = {"state": np.zeros((1, 4), np.float32)}
    policy.reset(1, target_return=20.0, cost_budget=0.0)
    tight = policy.act(obs)
    policy.reset(1, target_return=20.0, cost_budget=3.0)
    loose = policy.act(obs)
    assert tight[0, 0] < -0.2 and loose[0, 0] > 0.2


def test_cat_cost_feat_appends_the_detached_cost_embedding():
    """OSRL's cat_cost_feat: the policy head reads [state output, cost embedding]; the embedding's
    copy is detached, so the policy loss reaches the cost embedding only through attention."""
    torch.manual_seed(0)
    algo = CDT(CDTConfig(**{**TINY, "dropout": 0.0}, cat_cost_feat=True), _spec())
    model = algo.model
    width = model.embed["ctg"].out_features
    assert model.policy_head.gaussian.linear.in_features == 2 * width
    size, horizon = 2, algo.config.context_length
    mask = torch.ones(size, horizon, dtype=torch.bool)
    ctg = torch.tensor([[0.0] * horizon, [3.0] * horizon])
    latent = model.encode({"state": torch.randn(size, horizon, 4)})
    features, _, _ = model(
        torch.zeros(size, horizon),
        ctg,
        latent,
        torch.zeros(size, horizon, 2),
        torch.arange(horizon).repeat(size, 1),
        mask,
    )
    assert features.shape == (size, horizon, 2 * width)
    expected = model.embed["ctg"](ctg.unsqueeze(-1))
    torch.testing.assert_close(features[..., width:], expected)
    features[..., width:].sum().backward()
    grad = model.embed["ctg"].weight.grad
    assert grad is None or not grad.any()


def test_cosine_lr_decay_reaches_a_tenth_of_lr_at_the_last_update():
    """The `cpu` preset's schedule (FUSION's): after warmup the optimizer's lr follows the cosine
    down to lr / 10 at `steps`; with `lr_decay: none` it stays at lr."""
    torch.manual_seed(0)
    spec = _spec()
    steps = 6
    mask = torch.ones(4, TINY["context_length"], dtype=torch.bool)
    batch = window_batch(mask, {"state": torch.randn(4, TINY["context_length"], 4)})
    lrs = {}
    for decay in ("cosine", "none"):
        algo = CDT(CDTConfig(**{**TINY, "steps": steps, "warmup_steps": 2, "lr_decay": decay}), spec)
        lrs[decay] = [algo.update(batch, step)["lr"] for step in range(steps + 1)]
    assert lrs["cosine"][2] == pytest.approx(TINY["lr"])
    assert lrs["cosine"][-1] == pytest.approx(TINY["lr"] / 10)
    after_warmup = lrs["cosine"][2:]
    assert all(a > b for a, b in zip(after_warmup, after_warmup[1:], strict=False))
    assert lrs["none"][2:] == [pytest.approx(TINY["lr"])] * (steps - 1)
    with pytest.raises(UserError, match="lr_decay"):
        CDTConfig(**TINY, lr_decay="linear")


def test_cpu_preset_is_the_quick_model_with_the_cosine_schedule():
    from fusiondrive.algos.presets import build_config
    from fusiondrive.algos.registry import get_algorithm

    entry = get_algorithm("cdt")
    quick, cpu = build_config(entry, "quick"), build_config(entry, "cpu")
    assert quick.lr_decay == "none" and cpu.lr_decay == "cosine" and cpu.steps == 2 * quick.steps
    differing = {k for k in vars(quick) if getattr(quick, k) != getattr(cpu, k)}
    assert differing == {"steps", "lr_decay", "warmup_steps"}
