"""`fusiondrive drive` on the command line: options reach the drive spec; bad input is one line."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from pathlib import Path

import pytest

from fusiondrive.cli import main
from fusiondrive.data import human
from fusiondrive.data.storage import EpisodeRecord
from fusiondrive.envs.manual import ManualInput


def test_options_reach_the_drive_spec_and_quitting_is_reported(tmp_path: Path, monkeypatch, capsys) -> None:
    seen = {}

    def fake_drive(spec, out, *, driver, episodes, controls, window, created_by, on_episode):
        seen.update(spec=spec, driver=driver, episodes=episodes, controls=controls, command=created_by)
        record = EpisodeRecord({}, {}, {"rewards": [1.0] * 7, "costs": [0.0] * 7}, {"collision": True})
        on_episode(0, record)
        return human.DriveResult(manifest={}, finished_before=2, driven=[0], discarded=3, quit=True)

    monkeypatch.setattr(human, "drive", fake_drive)
    args = ["drive", "--out", str(tmp_path / "me"), "--driver", "alice", "--episodes", "5"]
    args += ["--roads", "straight,curve", "--density", "0.1", "--traffic-style", "calm", "--seed", "2"]
    assert main(args) == 0
    spec = seen["spec"]
    assert spec.env_config["roads"] == ["straight", "curve"] and spec.seed == 2
    assert spec.env_config["traffic_density"] == 0.1 and spec.env_config["traffic_style"] == "calm"
    assert spec.env_config["modalities"] == ["state", "lidar"]  # the quick preset: no BEV
    assert spec.scenario(3) == (200_003, "curve")
    assert seen["driver"] == "alice" and seen["episodes"] == 5 and isinstance(seen["controls"], ManualInput)
    assert "--traffic-style calm" in seen["command"]
    out = capsys.readouterr().out
    assert "episode 0: crashed, cost 0.00, 7 steps (saved)" in out
    assert "kept 3 finished episodes" in out and "quit during episode 3, which was not saved" in out


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--driver", "a b"], "--driver 'a b' is not a usable name"),
        (["--driver", "x", "--roads", "moon"], "unknown road 'moon'"),
        (["--driver", "x", "--traffic-style", "wild"], "unknown traffic_style 'wild'"),
        (["--driver", "x", "--seed", "100"], "--seed must be an integer in [0, 99]"),
        (["--driver", "x", "--episodes", "0"], "--episodes must be an integer"),
    ],
)
def test_bad_options_are_one_line(tmp_path: Path, capsys, args, needle) -> None:
    assert main(["drive", "--out", str(tmp_path / "me"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not (tmp_path / "me").exists()


def test_an_idm_collection_is_not_a_drive_dataset(tmp_path: Path) -> None:
    from fusiondrive.data.collect import build_spec, claim_directory
    from fusiondrive.errors import UserError

    out = tmp_path / "idm"
    spec = build_spec("smoke")
    claim_directory(out, spec.dataset_id(), {"preset": "smoke", "episodes": 6, "seed": 0})
    drive_spec = human.build_drive_spec("smoke")
    with pytest.raises(UserError, match=r"holds a different dataset \(preset 'smoke', 6 episodes"):
        claim_directory(out, drive_spec.dataset_id(), drive_spec.record())
