"""FUSION's recipe switches (docs/fusion.md, "Recipe") and fusion-paper, which undoes them."""

import dataclasses

import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import PAPER_SWITCHES, FusionAlgorithm, FusionConfig
from fusiondrive.algos.presets import build_config
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.algos.trainer import StepBatchSampler
from fusiondrive.errors import UserError
from tests.algos.helpers_fusion import TINY, make_batch, tiny_spec


def make_algo(**overrides) -> FusionAlgorithm:
    torch.manual_seed(0)
    return FusionAlgorithm(FusionConfig(context_length=6, **{**TINY, **overrides}), tiny_spec())


def test_budget_tokens_shift_each_window_by_one_slack_within_bounds():
    algo = make_algo(context_dropout=0.0, budget_slack=2.0, cost_scale=0.5)
    batch = make_batch(algo.spec, size=64, horizon=6, pad=tuple([2, 0] * 32))
    out = algo.augment(batch)
    shift = out.ctg - batch.ctg
    # One slack per window, the same for C_t and its target C_{t+1}, in [0, slack * scale].
    torch.testing.assert_close(shift, shift[:, :1].expand_as(shift))
    torch.testing.assert_close(out.next_ctg - batch.next_ctg, shift)
    assert shift.min() >= 0 and shift.max() <= 2.0 * 0.5 and shift.std() > 0.1
    torch.testing.assert_close(out.rtg, batch.rtg)  # returns are not relabelled
    torch.testing.assert_close(out.mask, batch.mask)  # no context dropout here
    paper = make_algo(context_dropout=0.0, cost_token="ctg").augment(batch)
    torch.testing.assert_close(paper.ctg, batch.ctg)


def test_context_dropout_keeps_a_suffix_that_ends_on_the_real_last_step():
    algo = make_algo(context_dropout=1.0, cost_token="ctg")
    batch = make_batch(algo.spec, size=200, horizon=6, pad=tuple([0] * 200))
    mask = algo.augment(batch).mask
    assert mask[:, -1].all()
    kept = mask.sum(1)
    # Every kept part is one contiguous suffix, of every length 1..H.
    for row, count in zip(mask, kept, strict=True):
        assert row[6 - count :].all() and not row[: 6 - count].any()
    assert set(kept.tolist()) == set(range(1, 7))
    none = make_algo(context_dropout=0.0).augment(batch).mask
    assert none.all()


def test_log1p_token_input_separates_small_budgets():
    model = make_algo().model
    values = torch.tensor([[0.0], [0.5], [10.0], [40.0]])
    np.testing.assert_allclose(
        model.token_input(values).squeeze(1).numpy(), np.log1p([0.0, 0.5, 10.0, 40.0]), rtol=1e-6
    )
    assert make_algo(token_transform="linear").model.token_input(values).equal(values)


def test_direct_conditioning_lets_the_cost_token_move_the_action_at_one_step():
    algo = make_algo()
    with torch.no_grad():  # a non-trivial residual path
        for p in algo.model.direct.parameters():
            p.normal_(0, 0.5)
    batch = make_batch(algo.spec, size=1, horizon=6, pad=(0,))
    algo.model.eval()
    out = algo.model(batch)
    low = algo.model.policy(out, dataclasses.replace(batch, ctg=torch.zeros_like(batch.ctg))).mode()
    high = algo.model.policy(out, dataclasses.replace(batch, ctg=torch.full_like(batch.ctg, 10.0))).mode()
    assert (low - high).abs().max() > 1e-3
    # Without it, the policy head reads only the transformer output.
    plain = make_algo(direct_conditioning=False)
    out = plain.model(batch)
    torch.testing.assert_close(
        plain.model.policy(out, batch).mode(), plain.model.policy_head(out.state_out).mode()
    )


class _Episodes:
    def __init__(self, costs, success=None):
        self.episode_costs = np.asarray(costs, dtype=np.float64)
        self.episodes = {"success": np.ones(len(costs), bool) if success is None else np.asarray(success)}


def test_cost_weighting_formula_and_floor():
    config = FusionConfig(**TINY)
    weights = FusionAlgorithm.sample_weights(_Episodes([0.0, 2.5, 9.0, 30.0]), config, np.arange(4))
    np.testing.assert_allclose(weights, [1.0, 0.75, 0.1, 0.1])
    uniform = FusionConfig(**{**TINY, "episode_weighting": "uniform"})
    assert FusionAlgorithm.sample_weights(_Episodes([0.0, 30.0]), uniform, np.arange(2)) is None


def test_failure_factor_scales_only_the_episodes_that_missed_the_goal():
    episodes = _Episodes([0.0, 1.0, 1.0, 30.0], success=[True, True, False, False])
    default = FusionAlgorithm.sample_weights(episodes, FusionConfig(**TINY), np.arange(4))
    np.testing.assert_allclose(default, [1.0, 0.9, 0.9, 0.1])  # factor 1: the cost weight alone
    config = FusionConfig(**{**TINY, "episode_weight_failure": 0.25})
    np.testing.assert_allclose(
        FusionAlgorithm.sample_weights(episodes, config, np.array([2, 1, 3])), [0.225, 0.9, 0.025]
    )
    with pytest.raises(UserError, match="episode_weight_failure"):
        FusionConfig(**{**TINY, "episode_weight_failure": 0.0})


class _EpisodesWithGaps(_Episodes):
    def __init__(self, costs, gaps, roads, success=None):
        super().__init__(costs, success)
        self.gaps, self.episode_roads = np.asarray(gaps, dtype=np.float64), np.asarray(roads)

    def episode_front_gaps_m(self):
        return self.gaps


def test_front_gap_factor_is_relative_to_each_roads_quantile():
    # straight: gaps 40, 20, 10 of the episodes that arrived -> median reference 20 (the crash's
    # 90 m counts for nothing); ramp: 8, 4 -> median 6
    episodes = _EpisodesWithGaps(
        costs=[0.0, 0.0, 2.5, 0.0, 0.0, 1.0],
        gaps=[40.0, 20.0, 10.0, 8.0, 4.0, 90.0],
        roads=["straight", "straight", "straight", "ramp", "ramp", "straight"],
        success=[True, True, True, True, True, False],
    )
    config = FusionConfig(**{**TINY, "episode_weight_front_gap_quantile": 0.5})
    # factor max(0.1, min(1, g / r)^2) times the cost weight (1, 1, 0.75, 1, 1)
    np.testing.assert_allclose(
        FusionAlgorithm.sample_weights(episodes, config, np.arange(5)), [1.0, 1.0, 0.1875, 1.0, 4 / 9]
    )
    np.testing.assert_allclose(
        FusionAlgorithm.sample_weights(episodes, config, np.array([4, 2])), [4 / 9, 0.1875]
    )
    floor = FusionConfig(**{**TINY, "episode_weight_front_gap_quantile": 1.0, "episode_weighting": "uniform"})
    # reference 40 m on the straight: 10 m gives (1/4)^2 = 1/16, under the floor 0.1
    np.testing.assert_allclose(
        FusionAlgorithm.sample_weights(episodes, floor, np.arange(3)), [1.0, 0.25, 0.1]
    )
    for bad in (0.0, 1.5):
        with pytest.raises(UserError, match="episode_weight_front_gap_quantile"):
            FusionConfig(**{**TINY, "episode_weight_front_gap_quantile": bad})


def test_weighted_batches_follow_the_weights_and_are_a_function_of_seed_and_step():
    weights = np.array([1.0, 0.0, 3.0])
    sampler = StepBatchSampler(3, 4000, seed=5, start_step=0, end_step=2, weights=weights)
    draws = np.array(sampler.indices(0))
    assert (draws == 1).sum() == 0
    assert abs((draws == 2).mean() - 0.75) < 0.03
    again = StepBatchSampler(3, 4000, seed=5, start_step=1, end_step=2, weights=weights)
    assert again.indices(0) == draws.tolist()  # resume-exact: independent of where it started
    with pytest.raises(ValueError):
        StepBatchSampler(3, 4, 0, 0, 1, weights=np.array([1.0, -1.0, 1.0]))


PRESET_DEPARTURES = {  # the switches only some presets turn on
    "cpu-ensemble": {"ensemble_size"},
    "cpu-safe": {
        "imitate_below_cost",
        "dynamics_target",
        "budget_frontier",
        "speed_guard_margin_kph",
        "leader_guard_decel_mps2",
        "yield_guard_horizon_s",
        "pace_input",
        "pace_kph",
    },
}


@pytest.mark.parametrize("preset", sorted(PRESET_DEPARTURES))
def test_fusion_paper_is_the_papers_text_and_fusion_is_not(preset):
    paper = build_config(get_algorithm("fusion-paper"), "quick")
    assert build_config(get_algorithm("fusion-paper"), preset) == dataclasses.replace(
        build_config(get_algorithm("fusion"), preset), **PAPER_SWITCHES
    )
    recipe = build_config(get_algorithm("fusion"), preset)
    others = set().union(*PRESET_DEPARTURES.values()) - PRESET_DEPARTURES[preset]
    for key, value in PAPER_SWITCHES.items():
        assert getattr(paper, key) == value
        if key in others:
            assert getattr(recipe, key) == value  # another preset's departure, not this one's
        else:
            assert getattr(recipe, key) != value
    assert not hasattr(FusionAlgorithm(paper, tiny_spec()).model, "direct")


def test_safe_preset_is_the_cpu_model_with_its_changes_and_no_cewm_drops_the_guards():
    entry = get_algorithm("fusion")
    cpu, safe = build_config(entry, "cpu"), build_config(entry, "cpu-safe")
    changed = {
        "imitate_below_cost",
        "dynamics_target",
        "budget_frontier",
        "speed_guard_margin_kph",
        "leader_guard_decel_mps2",
        "yield_guard_horizon_s",
        "cost_budget",
        "pace_input",
        "pace_kph",
    }
    assert dataclasses.replace(safe, **{k: getattr(cpu, k) for k in changed}) == cpu
    assert safe.cost_budget == 0.0  # the C0 it was measured at
    assert safe.pace_input and safe.pace_kph == 22.0  # the pace chosen on validation seeds
    no_cewm = build_config(get_algorithm("fusion-no-cewm"), "cpu-safe")
    assert not no_cewm.use_cewm and no_cewm.speed_guard_margin_kph is None
    assert no_cewm.leader_guard_decel_mps2 is None and safe.leader_guard_decel_mps2 == 4.0
    assert no_cewm.yield_guard_horizon_s is None and safe.yield_guard_horizon_s == 1.5
    assert no_cewm.imitate_below_cost == 0.05


def test_cpu_preset_is_the_quick_model_trained_longer():
    entry = get_algorithm("fusion")
    quick, cpu = build_config(entry, "quick"), build_config(entry, "cpu")
    assert cpu.steps > quick.steps and cpu.lr_decay == "cosine"
    assert (cpu.embed_dim, cpu.n_layers, cpu.context_length) == (
        quick.embed_dim,
        quick.n_layers,
        quick.context_length,
    )


def test_cosine_decay_runs_from_lr_to_a_tenth_after_warmup():
    from fusiondrive.models.optim import scheduled_lr, warmup_lr

    assert scheduled_lr(1.0, 9, 10, 110, "cosine") == pytest.approx(1.0)
    assert scheduled_lr(1.0, 60, 10, 110, "cosine") == pytest.approx(0.55)
    assert scheduled_lr(1.0, 110, 10, 110, "cosine") == pytest.approx(0.1)
    assert all(scheduled_lr(1.0, s, 10, 110, "none") == warmup_lr(1.0, s, 10) for s in range(0, 120, 7))


def test_a_calibrated_default_budget_is_what_reset_uses_unless_one_is_given():
    policy = make_algo().policy()
    policy.set_default_cost_budget(0.25)
    policy.reset(2)
    assert policy.ctg[:, 0].tolist() == pytest.approx([0.25 * policy.config.cost_scale] * 2)
    policy.reset(1, cost_budget=3.0)
    assert policy.ctg[0, 0].item() == pytest.approx(3.0 * policy.config.cost_scale)
