"""fusiondrive compare: episodes paired by scenario seed, gaps with standard errors, bad input refused."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fusiondrive.cli import main
from fusiondrive.errors import UserError
from fusiondrive.eval.compare import compare
from fusiondrive.eval.evaluate import SCHEMA_NAME, SCHEMA_VERSION

ENV = {"traffic_density": 0.1, "horizon": 100}


def _write(path, method, seed, setting, seeds, success, cost=None, env=ENV, members=None, details=None):
    """An evaluation file of ``seeds``' episodes; each failure a collision on the straight road
    unless ``details`` (one dict per episode) says otherwise."""
    episodes = [
        {
            "seed": s,
            "success": bool(ok),
            "cost": float(c),
            "reward": 10.0 * ok,
            "road": "straight",
            "collision": not ok,
            "out_of_road": False,
            "timeout": False,
            "overspeed_steps": 0,
            **(details[i] if details is not None else {}),
        }
        for i, (s, ok, c) in enumerate(
            zip(seeds, success, cost if cost is not None else [0.0] * len(seeds), strict=True)
        )
    ]
    config = {
        "method": method,
        "training_seed": seed,
        "setting": setting,
        "env_config": env,
        "density_factor": 1.0,
        "members": members,
    }
    path.write_text(
        json.dumps(
            {"schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "config": config, "episodes": episodes}
        )
    )
    return path


def test_gap_is_the_mean_paired_difference_with_its_standard_error(tmp_path):
    rng = np.random.default_rng(0)
    seeds = list(range(1_000_000, 1_000_040))
    a = rng.random((2, 40)) < 0.8  # two training seeds of A
    b = rng.random(40) < 0.6  # one expert
    cost_b = rng.random(40)
    # A's seed 1 comes in two files (two seed ranges), which must merge into one run.
    _write(tmp_path / "a0.json", "fusion", 0, "policy-mismatch", seeds, a[0])
    _write(tmp_path / "a1-first.json", "fusion", 1, "policy-mismatch", seeds[:25], a[1][:25])
    _write(tmp_path / "a1-rest.json", "fusion", 1, "policy-mismatch", seeds[25:], a[1][25:])
    _write(tmp_path / "b.json", "expert:cautious", None, "policy-mismatch", seeds, b, cost_b)
    (result,) = compare(f"{tmp_path}/a*.json", str(tmp_path / "b.json"))
    success = result.gaps[0]
    diff = a.mean(0) - b
    assert result.scenarios == 40 and result.seed_range == (seeds[0], seeds[-1])
    assert success.gap == pytest.approx(diff.mean())
    assert success.standard_error == pytest.approx(diff.std(ddof=1) / math.sqrt(40))
    assert success.per_run_a == pytest.approx(list(a.mean(1)))
    assert success.mean_b == pytest.approx(b.mean())
    low, high = success.ci95
    assert low < success.gap < high
    cost = result.gaps[1]
    assert cost.gap == pytest.approx(-cost_b.mean())


def test_settings_are_compared_separately_and_labels_name_the_sides(tmp_path, capsys):
    seeds = [1_000_000, 1_000_001, 1_000_002]
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        _write(tmp_path / f"a-{setting}.json", "fusion", 0, setting, seeds, [1, 1, 0])
        _write(tmp_path / f"b-{setting}.json", "fusion", 0, setting, seeds, [0, 1, 0])
    argv = [
        "compare",
        "--method",
        f"{tmp_path}/a-*.json",
        "--against",
        f"{tmp_path}/b-*.json",
        "--labels",
        "cpu,quick",
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "A = cpu, B = quick" in out
    rows = [line for line in out.splitlines() if "| success |" in line]
    assert [r.split("|")[1].strip() for r in rows] == ["policy-mismatch", "dynamics-mismatch"]
    assert all("+0.333" in r for r in rows)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (
            lambda d: _write(d / "b.json", "bc-safe", 0, "policy-mismatch", [1, 2], [1, 0]),
            "scenario seeds the others lack",
        ),
        (lambda d: _write(d / "a2.json", "fusion", 0, "policy-mismatch", [3], [1]), "in both"),
        (lambda d: _write(d / "a2.json", "dt", 1, "policy-mismatch", [1, 2, 3], [1, 1, 1]), "mixes methods"),
        (
            lambda d: _write(
                d / "b.json", "bc-safe", 0, "policy-mismatch", [1, 2, 3], [1, 0, 1], env={"x": 1}
            ),
            "different env configs",
        ),
        (
            lambda d: _write(d / "b.json", "bc-safe", 0, "dynamics-mismatch", [1, 2, 3], [1, 0, 1]),
            "no setting in common",
        ),
    ],
)
def test_bad_pairs_are_refused(tmp_path, make, message):
    _write(tmp_path / "a.json", "fusion", 0, "policy-mismatch", [1, 2, 3], [1, 0, 1])
    _write(tmp_path / "b.json", "bc-safe", 0, "policy-mismatch", [1, 2, 3], [0, 0, 1])
    make(tmp_path)
    with pytest.raises(UserError, match=message):
        compare(f"{tmp_path}/a*.json", str(tmp_path / "b.json"))


def test_seeds_one_side_lacks_are_refused_when_both_sides_are_one_method_and_seed(tmp_path):
    # A run with and without an acting setting: same method, same training seed on both sides.
    _write(tmp_path / "with.json", "fusion", 0, "policy-mismatch", [1, 2], [1, 1])
    _write(tmp_path / "without.json", "fusion", 0, "policy-mismatch", [1, 2, 3], [0, 1, 1])
    for method, against in (("with", "without"), ("without", "with")):
        with pytest.raises(UserError, match="scenario seeds the others lack.*--shared-seeds"):
            compare(str(tmp_path / f"{method}.json"), str(tmp_path / f"{against}.json"))
    # Asked to, it pairs on the two seeds both have: seed 1 (1 vs 0) and seed 2 (1 vs 1).
    (result,) = compare(str(tmp_path / "with.json"), str(tmp_path / "without.json"), shared_seeds=True)
    success = next(g for g in result.gaps if g.metric == "success")
    assert result.scenarios == 2 and result.seed_range == (1, 2)
    assert success.gap == pytest.approx(0.5) and success.mean_b == pytest.approx(0.5)


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    assert main(["compare", "--method", f"{tmp_path}/none-*.json", "--against", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "matches no file" in err and "\n" not in err


def test_a_directory_is_searched_like_report_inputs(tmp_path):
    """Nested evaluation files are found; other JSON beside them (a sweep summary) is skipped."""
    seeds = [1, 2, 3]
    (tmp_path / "a" / "seed0").mkdir(parents=True)
    _write(tmp_path / "a" / "seed0" / "pm.json", "fusion", 0, "policy-mismatch", seeds, [1, 1, 1])
    (tmp_path / "a" / "sweep.json").write_text(json.dumps({"points": []}))
    _write(tmp_path / "b.json", "bc-safe", 0, "policy-mismatch", seeds, [1, 0, 0])
    (result,) = compare(str(tmp_path / "a"), str(tmp_path / "b.json"))
    assert result.gaps[0].gap == pytest.approx(2 / 3)


def test_members_of_one_ensemble_are_separate_runs(tmp_path):
    seeds = list(range(2_000_000, 2_000_010))
    pair = [True] * 8 + [False] * 2
    _write(tmp_path / "pair.json", "fusion", 0, "policy-mismatch", seeds, pair, members=[0, 1])
    _write(tmp_path / "m0.json", "fusion", 0, "policy-mismatch", seeds, [True] * 5 + [False] * 5, members=[0])
    _write(tmp_path / "m1.json", "fusion", 0, "policy-mismatch", seeds, [True] * 7 + [False] * 3, members=[1])
    (result,) = compare(str(tmp_path / "pair.json"), f"{tmp_path}/m*.json")
    success = result.gaps[0]
    assert success.per_run_b == pytest.approx([0.5, 0.7]) and success.gap == pytest.approx(0.8 - 0.6)
    _write(tmp_path / "m1.json", "fusion", 0, "policy-mismatch", seeds, pair, members=[0])
    with pytest.raises(UserError, match=r"training seed 0 \(members \[0\]\)"):
        compare(str(tmp_path / "pair.json"), f"{tmp_path}/m*.json")


def test_what_a_method_observes_does_not_stop_a_pairing_but_how_the_traffic_drives_does(tmp_path):
    """A policy that reads an extra observation (the leader guard's) or another sensor drives the
    same scenarios: observation modalities are not part of the env config compared."""
    guarded = {**ENV, "modalities": ["state", "lidar", "leader"]}
    _write(tmp_path / "a.json", "fusion", 0, "policy-mismatch", [1, 2, 3], [1, 1, 1], env=guarded)
    other_sensor = {**ENV, "modalities": ["state"]}
    _write(tmp_path / "b.json", "bc-safe", 0, "policy-mismatch", [1, 2, 3], [0, 1, 1], env=other_sensor)
    (result,) = compare(str(tmp_path / "a.json"), str(tmp_path / "b.json"))
    assert result.gaps[0].metric == "success" and result.gaps[0].gap == pytest.approx(1 / 3)
    denser = {**ENV, "traffic_density": 0.2, "modalities": ["state"]}
    _write(tmp_path / "b.json", "bc-safe", 0, "policy-mismatch", [1, 2, 3], [0, 1, 1], env=denser)
    with pytest.raises(UserError, match="different env configs"):
        compare(str(tmp_path / "a.json"), str(tmp_path / "b.json"))
