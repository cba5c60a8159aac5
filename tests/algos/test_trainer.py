"""The one training loop: run dir, logs, checkpoints, bit-exact resume, NaN guard, user errors."""

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from fusiondrive.algos import load_algorithm, load_policy, registry
from fusiondrive.algos.base import Algorithm, SequenceConfig
from fusiondrive.algos.runs import CHECKPOINT_SCHEMA_VERSION
from fusiondrive.algos.trainer import train
from fusiondrive.cli import main
from fusiondrive.data.batch import SequenceBatch
from fusiondrive.errors import UserError
from fusiondrive.policy import Policy
from tests.algos.helpers_fusion import TINY, write_learnable_dataset

# Dropout on, so resume exactness also covers the RNG state.
SMALL = {**TINY, "context_length": 4, "batch_size": 6, "warmup_steps": 5, "dropout": 0.1}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_learnable_dataset(tmp_path_factory.mktemp("data") / "d", episodes=8)


def run(data_dir, out, steps=8, name="fusion", **kwargs):
    return train(
        name, data_dir, out, steps=steps, device="cpu", overrides=dict(SMALL), progress=False, **kwargs
    )


def weights(run_dir, which="final.pt"):
    return torch.load(run_dir / "checkpoints" / which, weights_only=False)["algo_state"]


def assert_same_state(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_same_state(a[key], b[key])
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same_state(x, y)
    else:
        assert a == b


def test_run_dir_contents_and_logs(data_dir, tmp_path):
    out = run(data_dir, tmp_path / "run", steps=6, log_every=3)
    record = json.loads((out / "run.json").read_text())
    from fusiondrive.data import OfflineDataset

    dataset = OfflineDataset(data_dir)
    assert record["algo"] == "fusion" and record["seed"] == 0
    assert record["dataset"]["fingerprint"] == dataset.fingerprint
    assert record["dataset"]["scenario_seeds"] == sorted(dataset.scenario_seeds)
    assert record["dataset"]["env_config"] == dataset.manifest["env_config"]
    assert record["config"]["context_length"] == 4 and record["data_spec"]["modalities"] == ["state", "lidar"]
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [row["step"] for row in lines] == [3, 6]
    for key in (
        "loss/act",
        "loss/rtg",
        "loss/ctg",
        "loss/dyn",
        "loss/bisim",
        "loss/total",
        "lr",
        "timesteps_per_s",
    ):
        assert np.isfinite(lines[-1][key])
    assert any((out / "tb").iterdir())
    assert (out / "checkpoints" / "final.pt").is_file() and (out / "checkpoints" / "last.pt").is_file()


def test_checkpoint_round_trip_gives_the_same_policy(data_dir, tmp_path):
    out = run(data_dir, tmp_path / "run", steps=4)
    algo = load_algorithm(out)
    assert_same_state(algo.state_dict()["model"], weights(out)["model"])
    policy, info = load_policy(out)
    assert info.algo == "fusion" and info.step == 4 and info.config["context_length"] == 4
    obs = {"state": np.ones((1, 19), np.float32), "lidar": np.full((1, 240), 0.5, np.float32)}
    policy.reset(1)
    again = algo.policy()
    again.reset(1)
    np.testing.assert_array_equal(policy.act(obs), again.act(obs))


def test_resume_reaches_the_same_final_weights_bit_exactly(data_dir, tmp_path):
    straight = run(data_dir, tmp_path / "straight", steps=10, checkpoint_every=100)
    interrupted = run(data_dir, tmp_path / "resumed", steps=6)
    train("fusion", data_dir, interrupted, steps=10, device="cpu", resume=True, progress=False)
    assert_same_state(weights(straight), weights(interrupted))
    steps = [json.loads(line)["step"] for line in (interrupted / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps))  # no duplicated log rows after the resume


def test_stop_at_segments_keep_the_runs_lr_schedule(data_dir, tmp_path):
    # The study trains its checkpoint curves in segments; with a cosine decay over the run, each
    # segment must stop inside the one schedule, not end a shorter run of its own.
    cosine = {**SMALL, "lr_decay": "cosine", "warmup_steps": 1}

    def fresh(out, steps, **kwargs):
        return train(
            "fusion", data_dir, out, steps=steps, device="cpu", overrides=cosine, progress=False, **kwargs
        )

    def resume(out, steps, **kwargs):
        return train(
            "fusion", data_dir, out, steps=steps, device="cpu", resume=True, progress=False, **kwargs
        )

    straight = fresh(tmp_path / "straight", 10, checkpoint_every=100)
    segmented = fresh(tmp_path / "segmented", 10, stop_at=4)
    assert not (segmented / "checkpoints" / "final.pt").exists()  # not finished: only last.pt
    assert torch.load(segmented / "checkpoints" / "last.pt", weights_only=False)["step"] == 4
    resume(segmented, 10, stop_at=10)
    assert_same_state(weights(straight), weights(segmented))
    # Ending a 4-step run and raising --steps instead restarts the cosine: other weights.
    raised = fresh(tmp_path / "raised", 4)
    resume(raised, 10)
    with pytest.raises(AssertionError):
        assert_same_state(weights(straight), weights(raised))
    with pytest.raises(UserError, match="cannot stop at update 12"):
        resume(segmented, 10, stop_at=12)


def test_a_run_validated_at_each_stop_trains_on_like_the_run_uninterrupted(data_dir, tmp_path):
    # Held-out validation at a segment's end draws from its own random stream: with it drawing from
    # the training stream, the segmented run's later updates differed from the straight run's.
    held_out = {"val_fraction": 0.25}
    straight = run(data_dir, tmp_path / "straight", steps=8, checkpoint_every=100, **held_out)
    segmented = run(data_dir, tmp_path / "segmented", steps=8, stop_at=3, **held_out)
    train("fusion", data_dir, segmented, steps=8, device="cpu", resume=True, progress=False, **held_out)
    assert_same_state(weights(straight), weights(segmented))

    def last_validation(out):
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        return {k: v for k, v in rows[-1].items() if k.startswith("val/")}

    assert last_validation(straight) and last_validation(straight) == last_validation(segmented)


def test_resume_from_a_mid_run_checkpoint(data_dir, tmp_path):
    straight = run(data_dir, tmp_path / "straight", steps=9)
    crashed = run(data_dir, tmp_path / "crashed", steps=9, checkpoint_every=4)
    # Pretend the run died after step 8: keep last.pt at step 8 and drop the final checkpoint.
    payload = torch.load(crashed / "checkpoints" / "last.pt", weights_only=False)
    assert payload["step"] == 9
    run(data_dir, tmp_path / "partial", steps=8, checkpoint_every=4)
    (crashed / "checkpoints" / "final.pt").unlink()
    (crashed / "checkpoints" / "last.pt").write_bytes(
        (tmp_path / "partial" / "checkpoints" / "last.pt").read_bytes()
    )
    train("fusion", data_dir, crashed, steps=9, device="cpu", resume=True, progress=False)
    assert_same_state(weights(straight), weights(crashed))


def test_validation_split_logs_held_out_loss(data_dir, tmp_path):
    out = run(data_dir, tmp_path / "run", steps=4, log_every=2, val_fraction=0.25, val_every=2)
    record = json.loads((out / "run.json").read_text())
    assert record["validation_episodes"]
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert np.isfinite(last["val/loss/act"])


@dataclass
class _NaNConfig(SequenceConfig):
    context_length: int = 2
    nan_at: int = 3


class _NaNPolicy(Policy):
    def reset(self, batch_size=1, **_):
        self.batch_size = batch_size

    def act(self, obs):
        return np.zeros((self.batch_size, 2), np.float32)


class _NaNAlgorithm(Algorithm):
    """Trains a scalar; reports a NaN loss at step ``nan_at``."""

    description = "test helper: NaN loss at a chosen step"
    config_cls = _NaNConfig

    def __init__(self, config, spec, device="cpu"):
        super().__init__(config, spec, device)
        self.weight = torch.zeros(1)

    def update(self, batch, step):
        # The trainer feeds the sampler's typed batch, on the training device.
        assert isinstance(batch, SequenceBatch) and batch.mask.dtype == torch.bool
        assert batch.actions.device == self.device
        self.weight += 1
        return {"loss/fine": 1.0, "loss/broken": float("nan") if step == self.config.nan_at else 0.5}

    def policy(self):
        return _NaNPolicy()

    def state_dict(self):
        return {"weight": self.weight.clone()}

    def load_state_dict(self, state):
        self.weight = state["weight"].clone()


def test_nan_loss_stops_with_step_and_term_and_keeps_last_good_checkpoint(data_dir, tmp_path, monkeypatch):
    # Registered for this test only, so `fusiondrive algos` elsewhere never lists it.
    entry = registry.AlgoEntry("test-nan-at-step", _NaNAlgorithm, _NaNAlgorithm.description)
    monkeypatch.setitem(registry._REGISTRY, entry.name, entry)
    out = tmp_path / "run"
    with pytest.raises(UserError, match=r"'loss/broken'.*step 3"):
        train("test-nan-at-step", data_dir, out, steps=10, device="cpu", progress=False, checkpoint_every=2)
    payload = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert payload["step"] == 2 and payload["algo_state"]["weight"].item() == 2
    assert not (out / "checkpoints" / "final.pt").exists()


def test_missing_modality_is_a_user_error_and_writes_nothing(data_dir, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(UserError, match="bev"):
        train(
            "fusion",
            data_dir,
            out,
            steps=2,
            device="cpu",
            overrides={"modalities": ["state", "bev"]},
            progress=False,
        )
    assert not out.exists()


def test_other_schema_checkpoint_is_a_user_error(data_dir, tmp_path):
    out = run(data_dir, tmp_path / "run", steps=2)
    path = out / "checkpoints" / "final.pt"
    payload = torch.load(path, weights_only=False)
    payload["schema_version"] = CHECKPOINT_SCHEMA_VERSION + 1
    torch.save(payload, path)
    with pytest.raises(UserError, match="schema version"):
        load_policy(out)


def test_other_user_errors(data_dir, tmp_path):
    with pytest.raises(UserError, match="unknown algorithm"):
        train("no-such-algo", data_dir, tmp_path / "a", steps=2)
    out = run(data_dir, tmp_path / "run", steps=2)
    with pytest.raises(UserError, match="already holds a run"):
        run(data_dir, out, steps=2)
    with pytest.raises(UserError, match="holds no run"):
        train("fusion", data_dir, tmp_path / "fresh", steps=2, resume=True)
    with pytest.raises(UserError, match="unknown config keys"):
        train("fusion", data_dir, tmp_path / "b", steps=2, overrides={"context_lenght": 3})
    with pytest.raises(UserError, match="unknown preset"):
        train("fusion", data_dir, tmp_path / "c", steps=2, preset="huge")
    with pytest.raises(UserError, match="not finished"):
        (out / "checkpoints" / "final.pt").unlink()
        load_policy(out)


def test_cli_train_and_algos(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    sets = [arg for k, v in SMALL.items() for arg in ("--set", f"{k}={v}")]
    code = main(
        [
            "train",
            "fusion-no-cbl",
            "--data",
            str(data_dir),
            "--out",
            str(out),
            "--steps",
            "2",
            "--device",
            "cpu",
            *sets,
        ]
    )
    assert code == 0 and (out / "checkpoints" / "final.pt").is_file()
    assert json.loads((out / "run.json").read_text())["config"]["use_cbl"] is False
    assert main(["train", "nope", "--data", str(data_dir), "--out", str(tmp_path / "x")]) == 2
    assert "unknown algorithm" in capsys.readouterr().err
    assert main(["algos"]) == 0
    listing = capsys.readouterr().out
    for name in ("fusion", "fusion-short", "fusion-no-cewm", "fusion-no-cbl", "dt"):
        assert any(line.split()[0] == name for line in listing.splitlines())


def test_worker_processes_see_the_same_batches(data_dir, tmp_path):
    inline = run(data_dir, tmp_path / "inline", steps=4)
    workers = run(data_dir, tmp_path / "workers", steps=4, num_workers=1)
    assert_same_state(weights(inline)["model"], weights(workers)["model"])


def test_on_progress_reports_the_runs_updates_from_where_this_call_starts(data_dir, tmp_path):
    seen = []
    out = run(data_dir, tmp_path / "run", steps=6, stop_at=2, on_progress=lambda d, t: seen.append((d, t)))
    assert seen == [(0, 6), (1, 6), (2, 6)]  # of the whole run's steps, not of this segment's
    resumed = []
    train(
        "fusion",
        data_dir,
        out,
        steps=6,
        device="cpu",
        resume=True,
        progress=False,
        on_progress=lambda d, t: resumed.append((d, t)),
    )
    assert resumed == [(2, 6), (3, 6), (4, 6), (5, 6), (6, 6)]
