"""Collect repair (issue 11 item 8), write failures as one line (item 11), Ctrl-C during
collection (item 5) and small messages (item 12), without a simulator."""

from __future__ import annotations

import dataclasses
import errno
import json
from pathlib import Path

import pytest

from fusiondrive import fsio
from fusiondrive.cli import main
from fusiondrive.data import collect as collect_module
from fusiondrive.data import export as export_module
from fusiondrive.data import schema
from fusiondrive.errors import Interrupted
from fusiondrive.fsio import WriteFailure


def _as_collection(directory: Path) -> collect_module.CollectionSpec:
    """Make a synthetic dataset look like the finished collection of a spec."""
    spec = collect_module.build_spec("smoke")
    manifest = json.loads((directory / schema.MANIFEST_NAME).read_text())
    manifest["dataset_id"] = spec.dataset_id()
    (directory / schema.MANIFEST_NAME).write_text(json.dumps(manifest))
    (directory / schema.COLLECTION_SPEC_NAME).write_text(
        json.dumps({"dataset_id": spec.dataset_id(), "spec": dataclasses.asdict(spec)})
    )
    return spec


def test_collect_rechecks_shards_against_the_manifest(dataset_dir: Path) -> None:
    spec = _as_collection(dataset_dir)
    assert collect_module._prepare_directory(dataset_dir, spec) is not None  # intact: nothing to do
    shards = sorted(dataset_dir.glob(schema.SHARD_GLOB))
    shards[0].unlink()  # a deleted shard
    data = bytearray(shards[1].read_bytes())
    data[len(data) // 2] ^= 0x01  # a bit-flipped shard
    shards[1].write_bytes(bytes(data))
    assert collect_module._prepare_directory(dataset_dir, spec) is None  # not complete any more
    assert not shards[1].exists() and not (dataset_dir / schema.MANIFEST_NAME).exists()
    assert all(p.exists() for p in shards[2:])  # intact shards are kept


def test_info_advice_is_said_once(dataset_dir: Path, capsys) -> None:
    sorted(dataset_dir.glob(schema.SHARD_GLOB))[0].unlink()
    assert main(["dataset", "info", str(dataset_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.count("re-collect") == 1, err


def test_a_full_disk_while_writing_a_shard_is_one_line(tmp_path: Path, monkeypatch) -> None:
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(collect_module, "write_shard", full)
    monkeypatch.setattr(collect_module, "drive_episode", lambda env, plan: None)
    task = collect_module.UnitTask(0, str(tmp_path / "unit-00000.h5"), "id", ())
    with pytest.raises(WriteFailure, match=r"^no space left on .* writing .*unit-00000\.h5") as caught:
        collect_module._run_unit(None, task)
    assert caught.value.exit_code == 1 and "\n" not in str(caught.value)


def test_h5py_style_errors_are_recognised(tmp_path: Path) -> None:
    err = RuntimeError(
        "Can't decrement id ref count (file write failed: errno = 28, error message = 'No space')"
    )
    with pytest.raises(WriteFailure, match="no space left"), fsio.write_errors(tmp_path / "x.h5"):
        raise err


def test_atomic_write_failure_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(WriteFailure), fsio.atomic_path(tmp_path / "x.json") as tmp:
        tmp.write_text("partial")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_export_refuses_when_the_disk_cannot_hold_it(tmp_path: Path, dataset_dir: Path, capsys, monkeypatch):
    class Usage:
        free = 1000

    monkeypatch.setattr(export_module.shutil, "disk_usage", lambda path: Usage())
    out = tmp_path / "export.h5"
    assert main(["dataset", "export", str(dataset_dir), "--format", "dsrl", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "no space left on" in lines[0] and "export:" in err  # progress shown
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".export")]


def test_ctrl_c_during_collection_says_what_was_kept(tmp_path: Path, monkeypatch) -> None:
    class Interrupting:
        retries: list = []

        def __iter__(self):
            raise KeyboardInterrupt

        def close(self) -> None:
            pass

    monkeypatch.setattr(collect_module, "run_tasks", lambda *a, **k: Interrupting())
    spec = collect_module.build_spec("smoke")
    with pytest.raises(Interrupted, match="0 of 3 work units are saved .* re-run the same command"):
        collect_module.collect(spec, tmp_path / "data", progress=False)


def test_empty_road_in_collect_is_refused(tmp_path: Path, capsys) -> None:
    out = tmp_path / "d"
    assert main(["collect", "--preset", "smoke", "--out", str(out), "--roads", "straight,,curve"]) == 2
    assert "has an empty name" in capsys.readouterr().err
    assert not out.exists()
