"""FUSION's weight average (``ema_decay``): training ends on an exponential moving average of
each member's weights, which is what acts; a resumed run, and one extended after it finished,
train on from the live weights as an uninterrupted run does."""

import copy

import pytest
import torch

from fusiondrive.algos.fusion import FusionAlgorithm, FusionConfig
from fusiondrive.algos.trainer import train
from fusiondrive.errors import UserError
from tests.algos.helpers_fusion import TINY, make_batch, tiny_spec, write_learnable_dataset

COMMON = dict(preset="quick", progress=False, threads=1, val_fraction=0.25)


def final_state(run):
    return torch.load(run / "checkpoints" / "final.pt", weights_only=False)["algo_state"]


def weights(algo):
    return {name: p.detach().clone() for name, p in algo.model.named_parameters()}


def test_ema_decay_is_checked():
    with pytest.raises(UserError, match="ema_decay must be in"):
        FusionConfig(ema_decay=1.0)
    assert FusionConfig(ema_decay=0.99).ema_decay == 0.99


def test_the_average_follows_its_formula_then_acts_and_training_goes_on_from_the_live_weights():
    torch.manual_seed(0)
    decay = 0.9
    spec = tiny_spec()
    algo = FusionAlgorithm(FusionConfig(context_length=4, **{**TINY, "ema_decay": decay, "steps": 20}), spec)
    batch = make_batch(spec, size=4, horizon=4)
    expected = None
    for step in range(5):
        algo.update(batch, step)
        live = weights(algo)
        rate = min(decay, (1 + step) / (10 + step))  # the first updates forget the start at once
        if expected is None:
            expected = live
        else:
            expected = {k: rate * v + (1 - rate) * live[k] for k, v in expected.items()}
    member = algo.members[0]
    for name, value in expected.items():
        torch.testing.assert_close(member.averaged[name], value)
    algo.after_training(None, None, seed=0)  # the end of training: the model takes the average
    for name, p in algo.model.named_parameters():
        torch.testing.assert_close(p, member.averaged[name], rtol=0, atol=0)
        torch.testing.assert_close(member.live[name], live[name], rtol=0, atol=0)
    # An update after the end (a run extended past its steps) starts from the live weights.
    state = copy.deepcopy(algo.state_dict())  # the optimizers must not share their moment tensors
    live_weights = state.pop("live")
    reference = FusionAlgorithm(algo.config, spec)  # the same state, holding the live weights
    reference.load_state_dict({**state, "model": {**state["model"], **live_weights}})
    assert reference.members[0].live is None
    for trained in (reference, algo):
        torch.manual_seed(1)  # the same dropout and augmentation draws
        trained.update(batch, 5)
    for name, p in algo.model.named_parameters():
        torch.testing.assert_close(p, dict(reference.model.named_parameters())[name], rtol=0, atol=0)
    assert member.live is None


def test_averaging_changes_no_update_and_a_resumed_run_ends_on_the_same_average(tmp_path):
    data = write_learnable_dataset(tmp_path / "data")
    averaging = {**TINY, "ema_decay": 0.8}
    plain = final_state(train("fusion", data, tmp_path / "plain", overrides=TINY, steps=6, **COMMON))
    whole = final_state(train("fusion", data, tmp_path / "whole", overrides=averaging, steps=6, **COMMON))
    # The live weights are the plain run's: averaging draws nothing and changes no update.
    for name, value in whole["live"].items():
        torch.testing.assert_close(value, plain["model"][name], rtol=0, atol=0)
    changed = [n for n, v in whole["live"].items() if not torch.equal(v, whole["model"][n])]
    assert changed  # the model that acts is the average, not the last weights
    for name, value in whole["averaged"].items():
        torch.testing.assert_close(whole["model"][name], value, rtol=0, atol=0)
    # Stopped after 3 updates and resumed: the same live weights and the same average.
    train("fusion", data, tmp_path / "split", overrides=averaging, steps=6, stop_at=3, **COMMON)
    split = final_state(train("fusion", data, tmp_path / "split", resume=True, progress=False, threads=1))
    for key in ("model", "averaged", "live"):
        for name, value in whole[key].items():
            torch.testing.assert_close(split[key][name], value, rtol=0, atol=0)
