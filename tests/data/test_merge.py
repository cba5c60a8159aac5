"""dataset merge: sources and seeds kept, mixed env configs / observations refused unless told."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fusiondrive.cli import main
from fusiondrive.data import schema
from fusiondrive.data.info import summarize, validate_dataset
from fusiondrive.data.merge import merge_datasets
from fusiondrive.data.sampler import OfflineDataset
from fusiondrive.errors import UserError


def _edit_env(directory: Path, **changes) -> None:
    """Rewrite a dataset's env config (manifest only: the merge reads it from there)."""
    path = directory / schema.MANIFEST_NAME
    manifest = json.loads(path.read_text())
    manifest["env_config"].update(changes)
    path.write_text(json.dumps(manifest))


def test_merge_keeps_every_episode_with_its_source_and_seeds(
    synthetic_dir: Path, tmp_path: Path, capsys, write_human_dataset
) -> None:
    human = write_human_dataset(tmp_path / "human")
    out = tmp_path / "merged"
    assert main(["dataset", "merge", str(synthetic_dir), str(human), "--out", str(out)]) == 0
    assert "merged 11 episodes (7 from" in capsys.readouterr().out
    assert validate_dataset(out) == []
    idm, person, merged = OfflineDataset(synthetic_dir), OfflineDataset(human), OfflineDataset(out)
    assert merged.episodes["index"].tolist() == list(range(11))
    for name in ("seeds", "driver_seeds", "sources", "drivers", "levels", "roads", "success"):
        expected = np.concatenate([idm.episodes[name], person.episodes[name]])
        np.testing.assert_array_equal(merged.episodes[name], expected, err_msg=name)
    np.testing.assert_array_equal(
        merged.steps["actions"], np.concatenate([idm.steps["actions"], person.steps["actions"]])
    )
    last = merged.num_episodes - 1
    np.testing.assert_array_equal(
        merged.final_observations["bev"][last], person.final_observations["bev"][-1]
    )
    manifest = merged.manifest
    assert manifest["env_config"]["roads"] == idm.manifest["env_config"]["roads"]  # straight is already in it
    ranges = [
        (e["first_index"], e["episodes"], e["fingerprint"]) for e in manifest["collection"]["merged_from"]
    ]
    assert ranges == [(0, 7, idm.fingerprint), (7, 4, person.fingerprint)]
    by_source = summarize(merged)["by_source"]
    assert by_source["human alice"]["episodes"] == 4
    assert sum(v["episodes"] for k, v in by_source.items() if k.startswith("idm ")) == 7
    # Deterministic: the same inputs give the same shards.
    again = merge_datasets([synthetic_dir, human], tmp_path / "again")
    assert again["fingerprint"] == manifest["fingerprint"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", "human", "merged", "synthetic"]


def test_mixed_env_configs_are_refused_unless_told_which_to_keep(
    synthetic_dir: Path, tmp_path: Path, write_human_dataset
) -> None:
    human = write_human_dataset(tmp_path / "human")
    _edit_env(human, traffic_density=0.3, roads=["straight+roundabout"])  # a route the IDM data lacks
    with pytest.raises(UserError, match=r"traffic_density is 0.15 in .* and 0.3 in .*--env-config-from"):
        merge_datasets([synthetic_dir, human], tmp_path / "merged")
    with pytest.raises(UserError, match="is not one of the inputs"):
        merge_datasets([synthetic_dir, human], tmp_path / "merged", env_config_from=tmp_path)
    manifest = merge_datasets([synthetic_dir, human], tmp_path / "merged", env_config_from=human)
    assert manifest["env_config"]["traffic_density"] == 0.3
    roads = OfflineDataset(synthetic_dir).manifest["env_config"]["roads"]
    assert manifest["env_config"]["roads"] == [*roads, "straight+roundabout"]  # every input's roads
    assert manifest["collection"]["env_config_from"] == str(human)


def test_mixed_observations_are_refused_unless_told_which_to_keep(
    synthetic_dir: Path, tmp_path: Path, capsys, write_human_dataset
) -> None:
    no_bev = write_human_dataset(tmp_path / "no-bev", modalities=("state", "lidar"))
    out = tmp_path / "merged"
    assert main(["dataset", "merge", str(synthetic_dir), str(no_bev), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "give --modalities state,lidar" in err and len(err.splitlines()) == 1 and not out.exists()
    args = [
        "dataset",
        "merge",
        str(synthetic_dir),
        str(no_bev),
        "--out",
        str(out),
        "--modalities",
        "state,lidar",
    ]
    assert main(args) == 0
    merged = OfflineDataset(out)
    assert merged.modalities == ("state", "lidar") and merged.manifest["env_config"]["modalities"] == [
        "state",
        "lidar",
    ]
    assert validate_dataset(out) == []
    # A modality of another shape is never kept: it would need reshaping.
    small_bev = write_human_dataset(tmp_path / "small-bev", bev_shape=(42, 42, 5))
    with pytest.raises(UserError, match=r"bev observations of shape \(42, 42, 5\).*refused, not reshaped"):
        merge_datasets([synthetic_dir, small_bev], tmp_path / "x", modalities=["state", "bev"])
    with pytest.raises(UserError, match="has no bev observations"):
        merge_datasets([synthetic_dir, no_bev], tmp_path / "x", modalities=["bev"])


def test_bad_merge_requests_are_one_line(synthetic_dir: Path, tmp_path: Path, capsys) -> None:
    for args, needle in [
        ([str(synthetic_dir)], "at least two input datasets"),
        ([str(synthetic_dir), str(synthetic_dir)], "named twice"),
        ([str(synthetic_dir), str(tmp_path / "nothing")], "does not exist"),
        (
            [str(synthetic_dir), str(synthetic_dir / schema.MANIFEST_NAME)],
            "is a file, not a dataset directory",
        ),
    ]:
        assert main(["dataset", "merge", *args, "--out", str(tmp_path / "m")]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err
    assert (
        main(["dataset", "merge", str(synthetic_dir), str(synthetic_dir), "--out", str(synthetic_dir)]) == 2
    )
    assert "named twice" in capsys.readouterr().err


def test_a_study_spec_names_a_merged_dataset_by_its_path(
    synthetic_dir: Path, tmp_path: Path, write_human_dataset
) -> None:
    from fusiondrive.pipeline import make_plan, parse_spec

    human = write_human_dataset(tmp_path / "human")
    merged = tmp_path / "merged"
    merge_datasets([synthetic_dir, human], merged)
    spec = parse_spec(
        {
            "name": "mixed",
            "dataset": {"path": str(merged)},
            "methods": ["fusion", "bc-safe"],
            "seeds": [0],
            "evaluate": {"settings": ["policy-mismatch"], "episodes": 2},
        }
    )
    jobs = {job.id: job for job in make_plan(spec, tmp_path / "study")}
    assert jobs["dataset.main"].params["path"] == str(merged)
    trains = [job for job in jobs.values() if job.kind == "train"]
    assert trains and all(job.params["data_dir"] == str(merged) for job in trains)
