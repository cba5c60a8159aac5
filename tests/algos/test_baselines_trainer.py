"""Every registered algorithm through the one training loop: `train` on an on-disk dataset, load
the policy from the run directory, act; resuming from a checkpoint ends on the same weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fusiondrive.algos.registry import get_algorithm
from fusiondrive.algos.runs import load_algorithm, load_policy
from fusiondrive.algos.trainer import train
from tests.algos.helpers_baselines import ALGORITHMS, tiny_config
from tests.algos.helpers_fusion import write_learnable_dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_learnable_dataset(tmp_path_factory.mktemp("baseline-data") / "d", episodes=6)


def _overrides(name):
    switch = get_algorithm(name).overrides  # the variant's own switch stays the registry's
    values = {k: v for k, v in dict(tiny_config(name), batch_size=8).items() if k not in switch}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}


def _train(name, data, out, steps, resume=False):
    return train(
        name,
        data,
        out,
        steps=steps,
        seed=0,
        device="cpu",
        resume=resume,
        overrides=None if resume else _overrides(name),
        log_every=1,
        checkpoint_every=2,
        progress=False,
    )


@pytest.mark.parametrize("name", ALGORITHMS)
def test_train_load_and_act(name, dataset_dir, tmp_path):
    run = _train(name, dataset_dir, tmp_path / "run", steps=3)
    policy, info = load_policy(run)
    assert info.algo == name
    from fusiondrive.data import OfflineDataset

    dataset = OfflineDataset(dataset_dir)
    obs = {m: dataset.observations[m][:2] for m in ("state", "lidar")}
    policy.reset(2)
    actions = policy.act(obs)
    assert actions.shape == (2, 2) and np.isfinite(actions).all()


def test_fisor_acts_among_more_candidates_on_the_weights_it_was_trained_with(dataset_dir, tmp_path):
    from fusiondrive.algos.runs import read_run_info
    from fusiondrive.errors import UserError

    run = _train("fisor", dataset_dir, tmp_path / "run", steps=3)
    trained_with = read_run_info(run).config["act_candidates"]
    assert trained_with != 16
    trained = load_algorithm(run)
    policy, info = load_policy(run, acting={"act_candidates": 16})
    acting = policy.act_fn.__self__  # the FISOR algorithm behind the feed-forward policy
    assert info.config["act_candidates"] == 16 and acting.act_noise.shape == (16, 2)
    assert trained.act_noise.shape == (trained_with, 2)
    for name, module in trained.modules().items():  # the same weights, only the acting differs
        for key, value in module.state_dict().items():
            torch.testing.assert_close(value, acting.modules()[name].state_dict()[key], msg=key)
    with pytest.raises(UserError, match="violation_cost: not an acting setting of fisor"):
        load_policy(run, acting={"violation_cost": 0.5})


@pytest.mark.parametrize("name", ["bcq-lag", "bear-lag", "cdt"])
def test_resume_matches_an_uninterrupted_run(name, dataset_dir, tmp_path):
    straight = load_algorithm(_train(name, dataset_dir, tmp_path / "straight", steps=4))
    _train(name, dataset_dir, tmp_path / "split", steps=2)
    resumed = load_algorithm(_train(name, dataset_dir, tmp_path / "split", steps=4, resume=True))
    a, b = straight.state_dict(), resumed.state_dict()
    flat_a, flat_b = _flatten(a), _flatten(b)
    assert flat_a.keys() == flat_b.keys()
    for key in flat_a:
        if isinstance(flat_a[key], torch.Tensor):
            torch.testing.assert_close(flat_a[key], flat_b[key], msg=key)
        else:
            assert flat_a[key] == pytest.approx(flat_b[key]), key


def _flatten(state, prefix=""):
    out = {}
    if isinstance(state, dict):
        for k, v in state.items():
            out.update(_flatten(v, f"{prefix}{k}/"))
    elif isinstance(state, (list, tuple)):
        for i, v in enumerate(state):
            out.update(_flatten(v, f"{prefix}{i}/"))
    else:
        out[prefix] = state
    return out
