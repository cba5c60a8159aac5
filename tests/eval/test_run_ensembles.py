"""Ensembles of independently trained runs, for any method (``fusiondrive evaluate RUN_A,RUN_B``):
the shared ``EnsemblePolicy`` combines the members' proposals by one rule, tells every member that
remembers its actions what was executed, and the evaluator resolves a run list into one target."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fusiondrive.algos import load_policy
from fusiondrive.algos.trainer import train
from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import resolve_target, split_run_list
from fusiondrive.policy import EnsemblePolicy, Policy, combine_actions
from tests.algos.helpers_fusion import TINY, write_learnable_dataset


class Scripted(Policy):
    """Always proposes ``action``; records what it was told was executed."""

    remembers_actions = True

    def __init__(self, action):
        self.action = np.asarray([action], dtype=np.float32)
        self.told: list[np.ndarray] = []

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None):
        self.told.clear()

    def act(self, obs):
        return self.action.copy()

    def executed(self, actions):
        self.told.append(actions.copy())


class Forgetful(Scripted):
    """Remembers its actions but never learned to be told otherwise."""

    executed = Policy.executed


def test_the_two_rules_on_hand_made_proposals():
    # [3 members, batch 1, (steering, throttle)]
    proposals = np.array([[[0.2, 0.8]], [[-0.4, 0.2]], [[0.5, -0.5]]], dtype=np.float32)
    np.testing.assert_allclose(combine_actions(proposals, "mean"), [[0.1, 0.5 / 3]], rtol=1e-6)
    np.testing.assert_allclose(combine_actions(proposals, "cautious"), [[0.1, -0.5]], rtol=1e-6)
    with pytest.raises(ValueError, match="must be one of"):
        combine_actions(proposals, "max")


def test_every_acting_member_is_told_the_executed_action():
    members = [Scripted([0.2, 0.8]), Scripted([-0.4, 0.2]), Scripted([0.5, -0.5])]
    ensemble = EnsemblePolicy(members, "cautious")
    ensemble.reset(1)
    action = ensemble.act({})
    np.testing.assert_allclose(action, [[0.1, -0.5]], rtol=1e-6)
    assert all(np.array_equal(m.told[-1], action) for m in members)
    ensemble.select_members([0, 1])  # the third proposes nothing and is told nothing
    np.testing.assert_allclose(ensemble.act({}), [[-0.1, 0.2]], rtol=1e-6)
    assert len(members[2].told) == 1
    with pytest.raises(UserError, match="choose from 0..2"):
        ensemble.select_members([3])
    with pytest.raises(NotImplementedError, match="remembers its actions but has no executed"):
        EnsemblePolicy([Forgetful([0.0, 0.0])], "mean").act({})


def _obs(rng, n=1):
    return {"state": rng.normal(size=(n, 19)).astype(np.float32), "lidar": rng.random((n, 240), np.float32)}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two Safe-BC runs and two CDT runs on one tiny dataset, one Safe-BC run on another."""
    root = tmp_path_factory.mktemp("ensembles")
    data = write_learnable_dataset(root / "data")
    other = write_learnable_dataset(root / "other", seed=1)
    common = dict(preset="quick", steps=2, progress=False, threads=1)
    small_cdt = {**TINY, "context_length": 3, "batch_size": 4}
    runs = {
        f"bc{s}": train("bc-safe", data, root / f"bc{s}", seed=s, overrides={"hidden": (16, 16)}, **common)
        for s in (0, 1)
    }
    for s in (0, 1):
        runs[f"cdt{s}"] = train("cdt", data, root / f"cdt{s}", seed=s, overrides=small_cdt, **common)
    runs["elsewhere"] = train("bc-safe", other, root / "elsewhere", overrides={"hidden": (16, 16)}, **common)
    return runs


def test_a_sequence_member_conditions_on_the_executed_action(trained):
    rng = np.random.default_rng(0)
    members = [load_policy(trained[f"cdt{s}"])[0] for s in (0, 1)]
    ensemble = EnsemblePolicy(members, "mean")
    ensemble.reset(1)
    executed = ensemble.act(_obs(rng))
    for member in members:
        torch.testing.assert_close(member.history[-1]["action"], torch.as_tensor(executed))
    ensemble.observe(np.ones(1), np.zeros(1))
    second = ensemble.act(_obs(rng))  # reads the executed action in its window
    assert second.shape == (1, 2) and len(members[0].history) == 2
    members[0].reset(1)
    with pytest.raises(RuntimeError, match="between act"):
        members[0].executed(executed)  # nothing acted since the reset


def test_a_run_list_resolves_to_one_ensemble_target(trained):
    target = f"{trained['bc0']},{trained['bc1']}"
    assert split_run_list(target) == [str(trained["bc0"]), str(trained["bc1"])]
    info = resolve_target(target, ensemble_action="mean")
    assert (info.kind, info.method, info.training_seed) == ("ensemble", "bc-safe", None)
    assert (info.members, info.ensemble_size, info.ensemble_action) == ([0, 1], 2, "mean")
    assert [m["training_seed"] for m in info.member_runs] == [0, 1]
    assert info.checkpoint_fingerprint.startswith("sha256:")
    policy = info.policy_factory()
    assert isinstance(policy, EnsemblePolicy) and len(policy.members) == 2
    chosen = resolve_target(target, members=[1])
    assert chosen.members == [1] and chosen.ensemble_action == "cautious"  # the default rule
    mixed = resolve_target(f"{trained['bc0']},{trained['cdt0']}")
    assert mixed.method == "bc-safe+cdt"


@pytest.mark.parametrize(
    "make_target, message",
    [
        (lambda t: f"{t['bc0']},{t['elsewhere']}", "trained on one dataset"),
        (lambda t: f"{t['bc0']},{t['bc0']}", "distinct run directories"),
        (lambda t: f"{t['bc0']},", "distinct run directories"),
        (lambda t: f"{t['bc0']},expert:cautious", "names an expert"),
    ],
)
def test_a_bad_run_list_is_a_one_line_error(trained, make_target, message):
    with pytest.raises(UserError, match=message):
        resolve_target(make_target(trained))
    with pytest.raises(UserError, match="unknown ensemble action"):
        resolve_target(f"{trained['bc0']},{trained['bc1']}", ensemble_action="max")


def test_an_ensemble_evaluation_is_recorded_whole_and_is_a_registry_method_of_its_own(tmp_path):
    from fusiondrive.eval.evaluate import default_out_path, evaluate
    from fusiondrive.eval.registry import registry_row
    from fusiondrive.eval.tables import display_name
    from tests.eval.fakes import make_fake_env
    from tests.eval.test_evaluate import fake_target

    member_runs = [
        dict(run_dir=f"runs/bc-s{k}", method="bc-safe", training_seed=k, checkpoint_fingerprint=f"h{k}")
        for k in (0, 1)
    ]
    info = dataclasses.replace(
        fake_target(), target="runs/bc-s0,runs/bc-s1", kind="ensemble", method="bc-safe", training_seed=None,
        members=[0, 1], ensemble_size=2, ensemble_action="cautious", member_runs=member_runs,
    )  # fmt: skip
    result = evaluate(
        info.target, "policy-mismatch", 4, 100, workers=1, out=tmp_path / "ensemble.json",
        env_factory=make_fake_env, target_info=info, verbose=False,
    )  # fmt: skip
    config = result["config"]
    assert (config["kind"], config["training_seed"], config["member_runs"]) == ("ensemble", None, member_runs)
    assert "evaluate runs/bc-s0,runs/bc-s1 " in config["command"]
    assert "--ensemble-action cautious" in config["command"]
    row = registry_row(result, "policy-mismatch", {})
    assert (row["method"], row["algorithm"], row["training_seed"]) == ("bc-safe-ensemble", "bc-safe", None)
    assert row["member_runs"] == member_runs and display_name(row["method"]) == "Safe BC (ensemble)"
    assert default_out_path(info, "policy-mismatch", 100, 4).parts[:2] == ("evals", "bc-safe-ensemble-fake")
    # The same evaluation under the other rule is another registry method, named by its rule.
    mean = {**result, "config": {**config, "ensemble_action": "mean"}}
    mean_row = registry_row(mean, "policy-mismatch", {})
    assert (mean_row["method"], mean_row["ensemble_action"]) == ("bc-safe-ensemble-mean", "mean")
    assert display_name(mean_row["method"]) == "Safe BC (ensemble, mean)"
