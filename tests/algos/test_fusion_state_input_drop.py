"""FUSION's ``state_input_drop``: entries of the state vector phi does not read (the previous action)."""

import dataclasses

import pytest
import torch

from fusiondrive.algos.fusion import FusionAlgorithm, FusionConfig
from fusiondrive.errors import UserError
from tests.algos.helpers_fusion import STATE_DIM, TINY, make_batch, tiny_spec

PREVIOUS_ACTION = (4, 5, 6)  # steering held, last steering, last throttle (docs/env.md)


def make_model(drop=()):
    torch.manual_seed(0)
    config = FusionConfig(modalities=("state", "lidar"), context_length=4, state_input_drop=drop, **TINY)
    return FusionAlgorithm(config, tiny_spec(("state", "lidar"))).model.eval()


def with_state_entries(batch, indices, value):
    state = batch.obs["state"].clone()
    state[..., list(indices)] = value
    return dataclasses.replace(batch, obs={**batch.obs, "state": state})


def policy_and_world_model(model, batch):
    with torch.no_grad():
        out = model(batch)
        return model.policy(out, batch).mode(), model.dynamics_heads["state"].mean(out.action_out)


def test_dropped_entries_change_nothing_the_model_computes_and_kept_ones_do():
    batch = make_batch(tiny_spec(("state", "lidar")), size=4, horizon=4)
    dropped = make_model(PREVIOUS_ACTION)
    base = policy_and_world_model(dropped, batch)
    moved = policy_and_world_model(dropped, with_state_entries(batch, PREVIOUS_ACTION, 0.97))
    for a, b in zip(base, moved, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # The same change moves the outputs of a model that reads every entry ...
    plain = make_model()
    plain_moved = policy_and_world_model(plain, with_state_entries(batch, PREVIOUS_ACTION, 0.97))[0]
    assert not torch.allclose(policy_and_world_model(plain, batch)[0], plain_moved)
    # ... and a kept entry still moves the dropping model's.
    speed = policy_and_world_model(dropped, with_state_entries(batch, (3,), 0.97))[0]
    assert not torch.allclose(speed, base[0])


def test_acting_ignores_the_dropped_entries_too():
    config = FusionConfig(
        modalities=("state", "lidar"), context_length=4, state_input_drop=PREVIOUS_ACTION, **TINY
    )
    policy = FusionAlgorithm(config, tiny_spec(("state", "lidar"))).policy()
    obs = {"state": torch.rand(1, STATE_DIM).numpy(), "lidar": torch.rand(1, 240).numpy()}
    other = {**obs, "state": obs["state"].copy()}
    other["state"][:, list(PREVIOUS_ACTION)] = 1.0 - other["state"][:, list(PREVIOUS_ACTION)]
    actions = []
    for observation in (obs, other):
        policy.reset(1)
        actions.append(policy.act(observation))
    torch.testing.assert_close(torch.as_tensor(actions[0]), torch.as_tensor(actions[1]), rtol=0, atol=0)


def test_the_world_model_still_learns_the_dropped_entries():
    """Targets are the true next state: the dynamics head's target for a dropped entry is unchanged."""
    batch = make_batch(tiny_spec(("state", "lidar")), size=3, horizon=4)
    dropped, plain = make_model(PREVIOUS_ACTION), make_model()
    with torch.no_grad():
        targets_dropped, _ = dropped.dynamics_targets(batch, dropped(batch))
        targets_plain, _ = plain.dynamics_targets(batch, plain(batch))
    torch.testing.assert_close(targets_dropped["state"], targets_plain["state"])
    assert targets_dropped["state"][..., list(PREVIOUS_ACTION)].abs().sum() > 0


@pytest.mark.parametrize(
    "drop, message",
    [((-1,), "distinct state indices"), ((4, 4), "distinct state indices")],
)
def test_bad_indices_are_refused(drop, message):
    with pytest.raises((ValueError, UserError), match=message):
        FusionConfig(modalities=("state", "lidar"), state_input_drop=drop, **TINY)


def test_an_index_past_the_state_is_refused_when_the_model_is_built():
    config = FusionConfig(modalities=("state", "lidar"), state_input_drop=(STATE_DIM,), **TINY)
    with pytest.raises(UserError, match=f"the state has {STATE_DIM} entries; use indices 0..{STATE_DIM - 1}"):
        FusionAlgorithm(config, tiny_spec(("state", "lidar")))


def test_it_needs_the_state_modality():
    with pytest.raises((ValueError, UserError), match="needs the state modality"):
        FusionConfig(modalities=("lidar",), state_input_drop=(4,), **TINY)
