"""dataset import: export -> import round-trips (same fingerprint); misfits are one line naming the field."""

from __future__ import annotations

import json
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from fusiondrive.cli import main
from fusiondrive.data import schema
from fusiondrive.data.export import export_dsrl, export_minari
from fusiondrive.data.imports import import_dataset
from fusiondrive.data.info import validate_dataset
from fusiondrive.data.sampler import OfflineDataset
from fusiondrive.errors import UserError


def assert_same_episodes(a: Path, b: Path) -> None:
    first, second = OfflineDataset(a), OfflineDataset(b)
    assert first.fingerprint == second.fingerprint
    for name in schema.EPISODE_FIELDS:
        np.testing.assert_array_equal(first.episodes[name], second.episodes[name], err_msg=name)
    for name in schema.STEP_FIELDS:
        np.testing.assert_array_equal(first.steps[name], second.steps[name], err_msg=name)
    for m in first.modalities:
        np.testing.assert_array_equal(
            first.read_observations(m, 0, first.num_steps - 1),
            second.read_observations(m, 0, second.num_steps - 1),
        )
        np.testing.assert_array_equal(first.final_observations[m], second.final_observations[m])


def test_dsrl_export_import_round_trips_to_the_same_fingerprint(
    synthetic_dir: Path, tmp_path: Path, capsys
) -> None:
    flat = tmp_path / "flat.h5"
    assert main(["dataset", "export", str(synthetic_dir), "--format", "dsrl", "--out", str(flat)]) == 0
    assert main(["dataset", "import", str(flat), "--format", "dsrl", "--out", str(tmp_path / "back")]) == 0
    assert "same fingerprint as the exported dataset" in capsys.readouterr().out
    assert validate_dataset(tmp_path / "back") == []
    assert_same_episodes(synthetic_dir, tmp_path / "back")
    manifest = json.loads((tmp_path / "back" / schema.MANIFEST_NAME).read_text())
    assert manifest["collection"]["imported_from"]["format"] == "dsrl"
    assert manifest["dataset_id"] == OfflineDataset(synthetic_dir).manifest["dataset_id"]
    assert manifest["env_config"] == OfflineDataset(synthetic_dir).manifest["env_config"]


def test_a_dataset_with_the_lane_leader_round_trips_through_dsrl(tmp_path: Path) -> None:
    from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset

    source = tmp_path / "leader"
    spec = SyntheticSpec(episodes=3, modalities=("state", "lidar", "leader"), seed=5)
    write_synthetic_dataset(source, spec)
    flat = export_dsrl(OfflineDataset(source), tmp_path / "flat.h5")
    with h5py.File(flat, "r") as h5:
        assert h5["observations"].shape[1] == 19 + 240 + 3  # state, lidar, leader, in that order
    result = import_dataset(flat, "dsrl", tmp_path / "back")
    assert result.same_as_source
    assert OfflineDataset(tmp_path / "back").modalities == ("state", "lidar", "leader")
    assert_same_episodes(source, tmp_path / "back")


def test_minari_export_import_round_trips_to_the_same_fingerprint(
    synthetic_dir: Path, tmp_path: Path
) -> None:
    pytest.importorskip("minari")
    exported = export_minari(OfflineDataset(synthetic_dir), tmp_path / "minari")
    result = import_dataset(exported, "minari", tmp_path / "back")
    assert result.same_as_source
    assert_same_episodes(synthetic_dir, tmp_path / "back")


def test_a_human_dataset_round_trips_with_its_source_and_driver(tmp_path: Path, write_human_dataset) -> None:
    human = write_human_dataset(tmp_path / "human")
    assert validate_dataset(human) == []
    flat = export_dsrl(OfflineDataset(human), tmp_path / "human.h5")
    assert import_dataset(flat, "dsrl", tmp_path / "back").same_as_source
    back = OfflineDataset(tmp_path / "back")
    assert back.episode_sources.tolist() == ["human"] * 4 and back.episode_drivers.tolist() == ["alice"] * 4
    assert np.isnan(back.episodes["target_speed_kph"]).all()


def _set_layout(value: dict) -> Callable[[h5py.File], None]:
    def change(h5: h5py.File) -> None:
        h5.attrs["observation_layout"] = json.dumps(value)

    return change


def _scale_actions(h5: h5py.File) -> None:
    h5["actions"][...] = h5["actions"][...] * 2.0


def _shift_costs(h5: h5py.File) -> None:
    h5["costs"][...] = h5["costs"][...] + 0.5


MISFITS = [
    (
        _set_layout({"lidar": [0, 240], "state": [240, 259]}),
        "observation layout: has modalities ['lidar', 'state', 'bev']",
    ),
    (_set_layout({"state": [0, 64], "lidar": [64, 259]}), "observation layout: gives state the shape (64,)"),
    (lambda h5: h5.attrs.__delitem__("observation_layout"), "attribute observation_layout is missing"),
    (_scale_actions, "action range: actions reach"),
    (lambda h5: h5.__delitem__("costs"), "field costs is missing"),
    (lambda h5: h5.__delitem__("cost_overspeed"), "field cost_overspeed is missing"),
    (_shift_costs, "field costs is not the sum of cost_collision, cost_out_of_road, cost_overspeed"),
    (lambda h5: h5.attrs.__delitem__("env_config"), "attribute env_config is missing"),
    (lambda h5: h5.__delitem__("episodes"), "group episodes/ is missing"),
    (lambda h5: h5.__delitem__("episodes/drivers"), "field episodes/drivers is missing"),
]


@pytest.mark.parametrize(("change", "needle"), MISFITS)
def test_a_misfit_dsrl_file_is_refused_naming_the_field(
    synthetic_dir: Path, tmp_path: Path, capsys, change, needle
) -> None:
    flat = export_dsrl(OfflineDataset(synthetic_dir), tmp_path / "flat.h5")
    with h5py.File(flat, "r+") as h5:
        change(h5)
    out = tmp_path / "back"
    assert main(["dataset", "import", str(flat), "--format", "dsrl", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flat.h5", "synthetic"]  # nothing left behind


def _minari_dataset(root: Path, observation_space, observations, monkeypatch) -> Path:
    """A one-episode Minari dataset written with Minari itself, not by fusiondrive's export."""
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    buffer = EpisodeBuffer(
        id=0,
        observations=observations,
        actions=np.zeros((3, 2), np.float32),
        rewards=[0.0] * 3,
        terminations=[False, False, True],
        truncations=[False] * 3,
        infos={},
    )
    root.mkdir()
    with monkeypatch.context() as patch, warnings.catch_warnings():
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        warnings.simplefilter("ignore", UserWarning)  # no env spec: Minari warns, as it should
        minari.create_dataset_from_buffers(
            dataset_id="other/thing-v0",
            buffer=[buffer],
            observation_space=observation_space,
            action_space=gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32),
            algorithm_name="test",
            description="not fusiondrive's",
            data_format="hdf5",
        )
    return root


def test_a_minari_dataset_in_another_layout_or_without_fusiondrive_fields_is_refused(
    tmp_path: Path, monkeypatch
) -> None:
    pytest.importorskip("minari")
    import gymnasium as gym

    flat = gym.spaces.Box(-np.inf, np.inf, shape=(259,), dtype=np.float32)
    other = _minari_dataset(tmp_path / "flat", flat, np.zeros((4, 259), np.float32), monkeypatch)
    with pytest.raises(UserError, match="observation layout: the observation space is Box"):
        import_dataset(other, "minari", tmp_path / "a")
    ours = gym.spaces.Dict(
        {
            "state": gym.spaces.Box(-np.inf, np.inf, shape=(19,), dtype=np.float32),
            "lidar": gym.spaces.Box(-np.inf, np.inf, shape=(240,), dtype=np.float32),
        }
    )
    observations = {"state": np.zeros((4, 19), np.float32), "lidar": np.zeros((4, 240), np.float32)}
    same_layout = _minari_dataset(tmp_path / "dict", ours, observations, monkeypatch)
    with pytest.raises(UserError, match="metadata fusiondrive.manifest.env_config is missing"):
        import_dataset(same_layout, "minari", tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_minari_import_without_minari_says_how_to_install_it(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "minari", None)  # `import minari` now raises ImportError
    (tmp_path / "m").mkdir()
    with pytest.raises(UserError, match=r"needs Minari, which is not installed; install the 'minari' extra"):
        import_dataset(tmp_path / "m", "minari", tmp_path / "back")
