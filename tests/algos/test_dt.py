"""The plain decision transformer: FUSION's size, (R, s, a) tokens, MSE actions, plain decrement."""

import numpy as np
import torch

from fusiondrive.algos.dt import DecisionTransformer, DTConfig
from fusiondrive.algos.fusion import FusionAlgorithm, FusionConfig
from fusiondrive.algos.registry import get_algorithm
from tests.algos.helpers_fusion import TINY, make_batch, tiny_spec


def test_dt_is_registered_with_three_tokens_per_step_and_mse_only():
    assert get_algorithm("dt").cls is DecisionTransformer
    torch.manual_seed(0)
    algo = DecisionTransformer(DTConfig(context_length=4, **TINY), tiny_spec())
    assert algo.model.token_kinds == ("rtg", "state", "action")
    batch = make_batch(algo.spec, size=2, horizon=4, pad=(1, 0))
    losses = algo.compute_losses(batch, with_bisim=False)
    assert set(losses) == {"act", "total"}
    out = algo.model(batch)
    mse = (algo.model.policy_head(out.state_out).mode() - batch.actions).pow(2).sum(-1)
    torch.testing.assert_close(losses["act"], mse[batch.mask].mean())
    maps = algo.attention_maps(batch)
    assert maps[0].shape == (2, 2, 12, 12)


def test_dt_has_the_same_transformer_and_encoder_size_as_fusion():
    dt = DecisionTransformer(DTConfig(**TINY), tiny_spec())
    fusion = FusionAlgorithm(FusionConfig(**TINY), tiny_spec())

    def count(module):
        return sum(p.numel() for p in module.parameters())

    assert count(dt.model.transformer) == count(fusion.model.transformer)
    assert count(dt.model.encoder) == count(fusion.model.encoder)


def test_dt_policy_uses_the_plain_return_decrement():
    algo = DecisionTransformer(DTConfig(context_length=3, reward_scale=1.0, **TINY), tiny_spec())
    policy = algo.policy()
    policy.reset(1, target_return=10.0)
    rng = np.random.default_rng(0)
    for reward in (2.0, 3.0, 1.0, 4.0):
        policy.act({"state": rng.random((1, 19), np.float32), "lidar": rng.random((1, 240), np.float32)})
        policy.observe(np.array([reward]), np.array([0.0]))
    np.testing.assert_allclose(np.array(policy.rtg_trace)[:, 0], [10, 8, 5, 4], atol=1e-5)
