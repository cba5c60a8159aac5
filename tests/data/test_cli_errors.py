"""Bad input to the data commands: exit code 2, one line naming the problem, nothing written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fusiondrive.cli import main
from fusiondrive.data import schema


def _run(capsys: pytest.CaptureFixture, args: list[str]) -> tuple[int, str]:
    code = main(args)
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--preset", "huge"], "unknown collect preset 'huge'"),
        (["--preset", "smoke", "--roads", "straight,moon"], "unknown road 'moon'"),
        (["--preset", "smoke", "--levels", "normal,insane"], "unknown driver level"),
        (["--preset", "smoke", "--density", "0"], "traffic_density must be in"),
        (["--preset", "smoke", "--density", "-0.5"], "traffic_density must be in"),
        (["--preset", "smoke", "--density", "50"], "traffic_density must be in"),
        (["--preset", "smoke", "--episodes", "0"], "--episodes must be an integer in [1"),
        (["--preset", "smoke", "--episodes", "-3"], "--episodes must be an integer in [1"),
        (["--preset", "smoke", "--seed", "100"], "--seed must be an integer in [0, 99]"),
        (["--preset", "smoke", "--workers", "0"], "workers must be a positive integer"),
        (["--preset", "smoke", "--backend", "spark"], "unknown backend 'spark'"),
    ],
)
def test_collect_rejects_bad_arguments(capsys, tmp_path: Path, extra: list[str], message: str) -> None:
    out = tmp_path / "data"
    code, err = _run(capsys, ["collect", "--out", str(out), *extra])
    assert code == 2
    assert err.startswith("error: ") and message in err
    assert len(err.splitlines()) == 1
    assert not out.exists()  # nothing half-written


def test_collect_out_is_a_file(capsys, tmp_path: Path) -> None:
    out = tmp_path / "file.txt"
    out.write_text("not a dataset")
    code, err = _run(capsys, ["collect", "--preset", "smoke", "--out", str(out)])
    assert code == 2 and "is a file" in err
    assert out.read_text() == "not a dataset"


def test_collect_into_a_different_dataset(capsys, tmp_path: Path) -> None:
    out = tmp_path / "data"
    out.mkdir()
    (out / schema.COLLECTION_SPEC_NAME).write_text(json.dumps({"dataset_id": "someone-else", "spec": {}}))
    code, err = _run(capsys, ["collect", "--preset", "smoke", "--out", str(out)])
    assert code == 2 and "holds a different dataset" in err
    assert sorted(p.name for p in out.iterdir()) == [schema.COLLECTION_SPEC_NAME]


def test_collect_into_an_unrelated_directory(capsys, tmp_path: Path) -> None:
    out = tmp_path / "data"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    code, err = _run(capsys, ["collect", "--preset", "smoke", "--out", str(out)])
    assert code == 2 and "not empty" in err


def test_info_on_missing_and_newer_dataset(capsys, tmp_path: Path, synthetic_dir: Path) -> None:
    code, err = _run(capsys, ["dataset", "info", str(tmp_path / "missing")])
    assert code == 2 and "does not exist" in err
    manifest_path = synthetic_dir / schema.MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text())
    manifest["schema_version"] = schema.SCHEMA_VERSION + 5
    manifest_path.write_text(json.dumps(manifest))
    code, err = _run(capsys, ["dataset", "info", str(synthetic_dir)])
    assert code == 2 and "newer than this fusiondrive supports" in err


def test_export_bad_format_and_existing_out(capsys, tmp_path: Path, synthetic_dir: Path) -> None:
    code, err = _run(
        capsys, ["dataset", "export", str(synthetic_dir), "--format", "csv", "--out", str(tmp_path / "x")]
    )
    assert code == 2 and "unknown export format 'csv'" in err
    existing = tmp_path / "exists.h5"
    existing.write_text("keep")
    code, err = _run(
        capsys, ["dataset", "export", str(synthetic_dir), "--format", "dsrl", "--out", str(existing)]
    )
    assert code == 2 and "already exists" in err and existing.read_text() == "keep"
