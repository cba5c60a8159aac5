"""Every registered algorithm (the registry's own list) has the interface and valid presets and is
listed by `fusiondrive algos`; the baselines are registered under their names; an unknown name is
a one-line user error (exit 2)."""

from __future__ import annotations

import dataclasses

import pytest

from fusiondrive.algos.base import AlgoConfig, Algorithm
from fusiondrive.algos.presets import PRESETS, build_config
from fusiondrive.algos.registry import get_algorithm, list_algorithms
from fusiondrive.cli import main
from fusiondrive.errors import UserError
from tests.algos.helpers_baselines import ALGORITHMS

BASELINES = ("bc-safe", "bcq-lag", "bear-lag", "cpq", "icil", "bnn", "gsa", "cdt", "fisor")


def test_the_baselines_are_registered_under_their_names():
    assert set(BASELINES) <= set(ALGORITHMS)


@pytest.mark.parametrize("name", ALGORITHMS)
def test_each_algorithm_is_registered_with_its_interface(name):
    entry = get_algorithm(name)
    assert entry.name == name
    assert issubclass(entry.cls, Algorithm)
    assert entry.description and "\n" not in entry.description
    assert issubclass(entry.cls.config_cls, AlgoConfig) and dataclasses.is_dataclass(entry.cls.config_cls)
    assert entry.sampler_kind in ("sequence", "transition")
    assert name in list_algorithms()


@pytest.mark.parametrize("name", ALGORITHMS)
@pytest.mark.parametrize("preset", PRESETS)
def test_presets_build_valid_configs(name, preset):
    config = build_config(get_algorithm(name), preset)
    assert config.steps > 0 and config.batch_size > 0
    assert set(config.modalities) <= {"state", "lidar", "bev"}


def test_paper_presets_are_larger_than_quick():
    for name in ALGORITHMS:
        quick, paper = (build_config(get_algorithm(name), p) for p in PRESETS)
        assert paper.steps > quick.steps, name


def test_algos_command_lists_every_algorithm(capsys):
    assert main(["algos"]) == 0
    out = capsys.readouterr().out
    for name in ALGORITHMS:
        line = next(line for line in out.splitlines() if line.split()[0] == name)
        assert get_algorithm(name).description in line


def test_unknown_algorithm_is_a_user_error(tmp_path, capsys):
    with pytest.raises(UserError, match="unknown algorithm 'nope'"):
        get_algorithm("nope")
    code = main(["train", "nope", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown algorithm 'nope'") and "bcq-lag" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()
