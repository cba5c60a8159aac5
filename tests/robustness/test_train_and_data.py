"""Training and dataset robustness (issue 11): locks (item 2), damaged data (item 4), flags
(item 7), collect repair (item 8), absolute dataset paths (item 9), checkpoint checksums and
small messages (item 12)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from fusiondrive import locks
from fusiondrive.algos.trainer import train
from fusiondrive.cli import main
from fusiondrive.data import schema
from fusiondrive.errors import UserError
from tests.algos.test_trainer import assert_same_state
from tests.robustness import helpers
from tests.robustness.conftest import TINY_SET, set_args

ROOT = Path(__file__).resolve().parents[2]


def _train_args(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "fusion", "--data", str(data), "--out", str(out), "--steps", "2", "--device", "cpu",
            "--threads", "1", *set_args(), *extra]  # fmt: skip


def _run(capsys: pytest.CaptureFixture, args: list[str]) -> tuple[int, str]:
    code = main(args)
    return code, capsys.readouterr().err.strip()


# ---- item 2: one writer per directory ------------------------------------------------------


HOLD_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from fusiondrive import locks
    with locks.hold(sys.argv[1], "train"):
        print("held", flush=True)
        time.sleep(60)
    """
)


def test_second_writer_is_refused_naming_the_holder(tmp_path: Path, dataset_dir: Path, capsys) -> None:
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_SCRIPT, str(out)], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        code, err = _run(capsys, _train_args(dataset_dir, out))
        assert code == 2 and len(err.splitlines()) == 1
        assert f"pid {holder.pid}" in err and "being written by another" in err
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path: Path) -> None:
    target = tmp_path / "run"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    locks.lock_path(target).write_text(json.dumps({"pid": dead.pid, "command": "train"}))
    with locks.hold(target, "train"):
        assert locks.read_holder(locks.lock_path(target))["pid"] == os.getpid()
    assert not locks.lock_path(target).exists()  # released and cleaned up


def test_lock_leaves_no_directories_it_created(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), locks.hold(tmp_path / "a" / "b" / "run", "train"):
        raise RuntimeError("boom")
    assert not (tmp_path / "a").exists()


# ---- item 4: damaged data never reaches training or export ----------------------------------


def _poison(directory: Path, field: str = "rewards") -> str:
    shard = sorted(directory.glob(schema.SHARD_GLOB))[1]
    with h5py.File(shard, "r+") as h5:
        values = h5[field][...]
        values[0] = np.nan
        h5[field][...] = values
    return shard.name


def test_training_refuses_nan_data_naming_shard_and_field(tmp_path, dataset_dir, capsys) -> None:
    shard = _poison(dataset_dir)
    out = tmp_path / "run"
    code, err = _run(capsys, _train_args(dataset_dir, out))
    assert code == 2 and len(err.splitlines()) == 1
    assert f"shard {shard}, field rewards holds NaN or inf" in err
    assert not out.exists()  # nothing written, no checkpoint called good


def test_export_refuses_a_bit_flipped_shard(tmp_path, dataset_dir, capsys) -> None:
    shard = sorted(dataset_dir.glob(schema.SHARD_GLOB))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    out = tmp_path / "export.h5"
    code, err = _run(capsys, ["dataset", "export", str(dataset_dir), "--format", "dsrl", "--out", str(out)])
    assert code == 2 and "error: " in err and shard.name in err
    assert not out.exists()


def test_checkpoint_with_non_finite_weights_is_never_written(tmp_path) -> None:
    import torch

    from fusiondrive.algos.runs import NonFiniteStateError, save_checkpoint

    path = tmp_path / "last.pt"
    with pytest.raises(NonFiniteStateError, match=r"normalizer\.mean"):
        save_checkpoint(path, {"step": 0, "algo_state": {"normalizer": {"mean": torch.tensor([np.nan])}}})
    assert not path.exists()


# ---- item 7: training flags are checked before anything is written -------------------------


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--log-every", "0"], "--log-every must be an integer >= 1"),
        (["--checkpoint-every", "0"], "--checkpoint-every must be an integer >= 1"),
        (["--workers", "-1"], "--workers must be an integer >= 0"),
        (["--val-fraction", "1.5"], "--val-fraction must be in [0, 1)"),
        (["--set", "context_length=abc"], "config value context_length must be of type int, got 'abc'"),
        (
            ["--set", "imitate_levels=[human]"],
            "imitate_levels names human, which no episode of this dataset has (its levels: aggressive, "
            "cautious, normal, reckless); name levels it has",
        ),
    ],
)
def test_bad_training_flags(tmp_path, dataset_dir, capsys, extra, message) -> None:
    out = tmp_path / "run"
    code, err = _run(capsys, _train_args(dataset_dir, out, *extra))
    assert code == 2, err
    assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1
    assert not out.exists()
    code, err = _run(capsys, _train_args(dataset_dir, out))  # the next attempt is not blocked
    assert code == 0, err


# ---- item 9: runs store an absolute dataset path; a moved dataset is named as such ------------


def test_run_records_absolute_dataset_path(tmp_path, dataset_dir, capsys, monkeypatch) -> None:
    monkeypatch.chdir(dataset_dir.parent)
    code, err = _run(capsys, _train_args(Path("data"), Path("run")))
    assert code == 0, err
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["dataset"]["path"] == str(dataset_dir.resolve())

    from fusiondrive.algos.runs import open_run_dataset, read_run_info

    dataset_dir.rename(tmp_path / "elsewhere")
    monkeypatch.chdir("/")
    with pytest.raises(UserError, match="which is moved or missing"):
        open_run_dataset(read_run_info(tmp_path / "run"))


# ---- item 12: checkpoints carry a checksum that loading verifies ----------------------------


def test_bit_flipped_checkpoint_is_refused(tmp_path, dataset_dir, capsys) -> None:
    from fusiondrive.algos import load_policy

    out = tmp_path / "run"
    assert _run(capsys, _train_args(dataset_dir, out))[0] == 0
    final = out / "checkpoints" / "final.pt"
    data = bytearray(final.read_bytes())
    data[len(data) // 3] ^= 0x10
    final.write_bytes(bytes(data))
    with pytest.raises(UserError, match="checksum does not match"):
        load_policy(out)


# ---- item 5: Ctrl-C during training exits 130 and says how to resume ------------------------


def test_ctrl_c_during_training_exits_130_with_resume_hint(tmp_path, dataset_dir) -> None:
    out = tmp_path / "run"
    args = _train_args(dataset_dir, out)
    args[args.index("--steps") + 1] = "100000"
    args += ["--checkpoint-every", "5"]
    exe = Path(sys.executable).parent / "fusiondrive"
    env = {**os.environ, "SDL_AUDIODRIVER": "dummy", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [str(exe), *args],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=env,
        preexec_fn=helpers.default_sigint,
    )
    last = out / "checkpoints" / "last.pt"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not last.exists():
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(2)  # SIGINT
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("interrupted:")]
    assert len(lines) == 1 and "--resume" in lines[0] and "is kept" in lines[0]
    assert "Traceback" not in stderr


@pytest.mark.parametrize("stop_signal", ["SIGINT", "SIGTERM"])
def test_a_stop_signal_keeps_the_current_step_and_resume_continues_bit_identically(
    tmp_path, dataset_dir, stop_signal
) -> None:
    """Ctrl-C or SIGTERM long after the last periodic checkpoint: the run keeps the update it
    was at (not step 0), says so, and --resume from there ends on the weights of a run that was
    never stopped."""
    out = tmp_path / "run"
    args = _train_args(dataset_dir, out)
    args[args.index("--steps") + 1] = "100000"
    args += ["--checkpoint-every", "100000", "--log-every", "1"]  # no checkpoint but step 0's
    exe = Path(sys.executable).parent / "fusiondrive"
    env = {**os.environ, "SDL_AUDIODRIVER": "dummy", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [str(exe), *args],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=env,
        preexec_fn=helpers.default_sigint,
    )
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not metrics.exists() or len(metrics.read_text().splitlines()) < 3):
        time.sleep(0.1)
    proc.send_signal(getattr(signal, stop_signal))
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    kept = torch.load(out / "checkpoints" / "last.pt", weights_only=False)["step"]
    assert kept >= 3  # where it was stopped, not the step-0 checkpoint
    lines = [line for line in stderr.splitlines() if line.startswith("interrupted:")]
    assert len(lines) == 1 and f"(step {kept}) is kept" in lines[0] and "--resume" in lines[0], stderr
    assert "Traceback" not in stderr

    overrides = {key: int(value) for key, value in (pair.split("=") for pair in TINY_SET)}
    common = {"device": "cpu", "progress": False, "threads": 1, "stop_at": kept + 2}
    train("fusion", dataset_dir, out, resume=True, **common)
    straight = tmp_path / "straight"
    train("fusion", dataset_dir, straight, steps=100000, overrides=overrides, **common)
    resumed_state = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    straight_state = torch.load(straight / "checkpoints" / "last.pt", weights_only=False)
    assert resumed_state["step"] == straight_state["step"] == kept + 2
    assert_same_state(resumed_state["algo_state"], straight_state["algo_state"])
