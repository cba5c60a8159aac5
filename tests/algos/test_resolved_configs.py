"""The resolved config (class defaults <- preset YAML <- registry switch) of every registered
algorithm and preset equals a recorded snapshot, field by field.

A refactor of the config classes (e.g. moving shared fields into a base class) must leave every
resolved value alone; this catches a default that moved or changed on the way. When a default
or preset is changed on purpose, rewrite the snapshot and review its diff:

    python -m tests.algos.test_resolved_configs
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fusiondrive.algos.presets import build_config, config_to_dict, preset_names
from fusiondrive.algos.registry import get_algorithm, list_algorithms

SNAPSHOT = Path(__file__).parent / "snapshots" / "resolved_configs.json"


def resolved_configs() -> dict[str, dict]:
    """``{"<algorithm>/<preset>": config_to_dict(...)}`` for every registered algorithm and preset."""
    return {
        f"{name}/{preset}": config_to_dict(build_config(entry, preset))
        for name, entry in list_algorithms().items()
        for preset in preset_names(entry)
    }


def _snapshot() -> dict[str, dict]:
    return json.loads(SNAPSHOT.read_text())


def test_every_algorithm_and_preset_is_in_the_snapshot():
    assert sorted(resolved_configs()) == sorted(_snapshot())


@pytest.mark.parametrize("key", sorted(resolved_configs()))
def test_resolved_config_equals_the_snapshot_field_by_field(key):
    expected = _snapshot().get(key)
    assert expected is not None, f"{key} is not in {SNAPSHOT.name}; rewrite the snapshot (module docstring)"
    name, preset = key.rsplit("/", 1)
    actual = json.loads(json.dumps(config_to_dict(build_config(get_algorithm(name), preset))))  # as stored
    assert sorted(actual) == sorted(expected), f"{key}: fields differ"
    for field_name, value in expected.items():
        assert actual[field_name] == value, (
            f"{key}: {field_name} = {actual[field_name]!r}, snapshot {value!r}"
        )


def write_snapshot() -> None:
    configs = resolved_configs()
    lines = ",\n".join(
        f" {json.dumps(k)}: {json.dumps(v, sort_keys=True)}" for k, v in sorted(configs.items())
    )
    SNAPSHOT.write_text("{\n" + lines + "\n}\n")


if __name__ == "__main__":
    write_snapshot()
    print(f"wrote {SNAPSHOT}")
