"""End to end on a tiny learnable dataset: the losses fall and the policy imitates the data."""

import json

import numpy as np
import pytest

from fusiondrive.algos import load_policy
from fusiondrive.algos.trainer import train
from tests.algos.helpers_fusion import TINY, expert_action, write_learnable_dataset


@pytest.mark.parametrize("name", ["fusion", "dt"])
def test_loss_falls_and_policy_imitates(tmp_path, name):
    data = write_learnable_dataset(tmp_path / "data", episodes=16, seed=1)
    overrides = {
        **TINY,
        "context_length": 4,
        "batch_size": 16,
        "warmup_steps": 20,
        "lr": 3e-3,
        "grad_clip": 1.0,
    }
    out = train(
        name,
        data,
        tmp_path / "run",
        steps=250,
        device="cpu",
        overrides=overrides,
        log_every=25,
        progress=False,
    )
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["loss/act"] < rows[0]["loss/act"] - 0.5
    if name == "fusion":
        assert rows[-1]["loss/dyn"] < rows[0]["loss/dyn"] and rows[-1]["loss/rtg"] < rows[0]["loss/rtg"]

    policy, _ = load_policy(out)
    rng = np.random.default_rng(123)  # fresh states, not the training ones
    policy.reset(64)
    errors, baseline = [], []
    for _ in range(4):
        state = rng.normal(size=(64, 19)).astype(np.float32)
        action = policy.act({"state": state, "lidar": rng.random((64, 240), np.float32)})
        policy.observe(np.ones(64), np.zeros(64))
        target = expert_action(state)
        errors.append(np.mean((action - target) ** 2))
        baseline.append(np.mean(target**2))  # the error of always acting 0
    assert np.mean(errors) < 0.3 * np.mean(baseline)


def test_learnable_dataset_actions_follow_the_expert(tmp_path):
    from fusiondrive.data import OfflineDataset

    dataset = OfflineDataset(write_learnable_dataset(tmp_path / "d", episodes=5))
    assert dataset.num_episodes == 5
    np.testing.assert_allclose(
        dataset.steps["actions"], expert_action(dataset.observations["state"]), atol=1e-6
    )
