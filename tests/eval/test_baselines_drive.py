"""Every registered method, trained briefly on real IDM driving, keeps a real straight road.

A failure like the one ICIL had at the quick scale (its policy steered off every road within
8-28 steps while its training loss looked fine) is invisible to a unit test on synthetic
tensors; this one trains each method from the registry for a few hundred updates on a handful of
cautious/normal IDM episodes on the straight road (state + lidar, horizon 150) and drives its
policy there in MetaDrive on two held-out scenario seeds. Leaving the road, in either episode,
fails the method by name.

BEAR-Lag's quick preset warm-starts its actor on the behaviour alone for 500 updates (BEAR's
own warm start), so at 400 updates this test drives that actor; with its critics' terms
switched on after 200 of the 400 updates it left the road at step 66 of one episode (tau 0.05
critics fitted to 6 episodes; at the quick scale the same recipe drives at success 0.51-0.60
and cost under kappa over 3 seeds, docs/baselines.md).

CPQ used to leave it (after 56 and 67 steps here; a strict expected failure until the fix):
its cost critic sat above the per-step threshold on every state, masking the whole reward
side, so its actor only descended a flat Q_c. With a VAE that keeps its KL (the OOD detector)
and the min over the twin target cost critics it keeps the road here, and drives in part of the
quick study's episodes (docs/baselines.md, "cpq").
"""

from __future__ import annotations

import dataclasses

import pytest

from fusiondrive.algos.registry import list_algorithms

pytestmark = pytest.mark.metadrive

HORIZON = 150
STEPS = 400
# Small networks and short contexts: the point is whether the update rule learns to keep a lane,
# not its capacity or its memory (a context of 5 steps, fusion-short's, cuts the sequence models'
# time here by about half).
TINY = {
    "context_length": 5,
    "batch_size": 64,
    "embed_dim": 32,
    "feature_dim": 32,
    "latent_dim": 16,
    "encoder_hidden": 64,
    "n_layers": 1,
    "hidden": (64, 64),
}


@pytest.fixture(scope="module")
def straight_road_data(tmp_path_factory):
    from fusiondrive.data.collect import build_spec, collect
    from fusiondrive.executor import ExecutorConfig
    from tests.shared import built_once

    def build(out):
        spec = build_spec("smoke", episodes=6, roads=["straight"], levels=["cautious", "normal"], bev=False)
        spec = dataclasses.replace(spec, env_config={**spec.env_config, "horizon": HORIZON})
        collect(spec, out, executor=ExecutorConfig(workers=1), progress=False)

    # Both pytest-xdist workers drive methods of this file: one collection serves them both.
    return built_once(tmp_path_factory, "straight-road-data", build)


@pytest.mark.parametrize("method", list_algorithms())
def test_a_briefly_trained_policy_keeps_a_straight_road(method, straight_road_data, tmp_path):
    from fusiondrive.algos.presets import build_config
    from fusiondrive.algos.registry import get_algorithm
    from fusiondrive.algos.trainer import train
    from fusiondrive.eval.evaluate import evaluate

    entry = get_algorithm(method)
    fields = {f.name for f in dataclasses.fields(entry.cls.config_cls)}
    overrides = {k: v for k, v in TINY.items() if k in fields}
    build_config(entry, "quick", overrides, STEPS)  # the overrides fit this method's config
    run = train(method, straight_road_data, tmp_path / "run", preset="quick", steps=STEPS, seed=0,
                overrides=overrides, progress=False, threads=1)  # fmt: skip
    result = evaluate(
        str(run), "policy-mismatch", 2, 1_000_000, roads=["straight"], workers=1, out=tmp_path / "eval.json",
        verbose=False, in_process=True,
    )  # fmt: skip
    episodes = result["episodes"]
    assert len(episodes) == 2
    left_road = [(e["seed"], e["length"]) for e in episodes if e["out_of_road"]]
    assert not left_road, f"{method} left the straight road (seed, step): {left_road}"
