"""The Ray backend gives the same records as the local process pool for the same seeds."""

from __future__ import annotations

import pytest

from tests.eval.test_evaluate import run

ray = pytest.importorskip("ray")


@pytest.mark.ray
def test_local_and_ray_give_identical_records(tmp_path):
    local = run(tmp_path, episodes=6, workers=2, backend="local", out=tmp_path / "local.json")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run(tmp_path, episodes=6, workers=2, backend="ray", out=tmp_path / "ray.json")
    finally:
        ray.shutdown()
    assert on_ray["config"]["backend"] == "ray"
    assert on_ray["episodes"] == local["episodes"]
    assert on_ray["aggregates"] == local["aggregates"]
