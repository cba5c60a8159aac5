"""Shared by the pipeline tests: a small valid study spec and a way to change one key of it."""

from __future__ import annotations

import copy

BASE = {
    "name": "t",
    "dataset": {"preset": "smoke"},
    "methods": ["bc-safe", "expert:normal"],
    "seeds": [0, 1],
    "train": {"preset": "quick", "steps": 4},
    "evaluate": {"settings": ["policy-mismatch"], "episodes": 2},
}


def spec_with(**changes):
    data = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        target = data
        keys = dotted.split("__")
        for key in keys[:-1]:
            target = target.setdefault(key, {})
        target[keys[-1]] = value
    return data
