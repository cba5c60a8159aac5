"""Preset files: a variant's YAML inherits its parent's and holds only what differs."""

from __future__ import annotations

import pytest

from fusiondrive.algos.dt import DTConfig
from fusiondrive.algos.presets import build_config, preset_names, preset_values
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.errors import UserError


def test_dt_presets_are_fusions_with_only_their_own_differences():
    dt, fusion = get_algorithm("dt"), get_algorithm("fusion")
    assert preset_names(dt) == preset_names(fusion)
    for preset in preset_names(fusion):
        expected = preset_values(fusion, preset)
        if preset == "quick":
            expected |= {"batch_size": 32, "lr": 3e-4}
        assert preset_values(dt, preset) == expected, preset


@pytest.mark.parametrize("preset", preset_names(get_algorithm("dt")))
def test_inherited_presets_leave_the_plain_dt_method_alone(preset):
    # The fields DTConfig sets itself define the method; no inherited fusion.yaml section may.
    config = build_config(get_algorithm("dt"), preset)
    for name in DTConfig.__annotations__:
        assert getattr(config, name) == getattr(DTConfig(), name), (preset, name)


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(UserError, match="unknown preset 'nope' for dt; choose one of quick, paper"):
        build_config(get_algorithm("dt"), "nope")
