"""A small study's registry, job plan and job states against a golden copy.

``golden/tiny_study.txt`` was first written by the single-module pipeline (``pipeline.py`` at
commit 6ee8d1a) before it became the ``fusiondrive.pipeline`` package, and the package matched
it byte for byte; it was rewritten once since, when the dataset schema (version 2: episode
sources) and the training kernels (fused AdamW, the cheaper dropout mask) changed the dataset
fingerprint and the weights on purpose. The study exercises every job kind: it collects its
smoke dataset, trains three baselines (one constrained, so ``constraints.jsonl`` fills),
calibrates CDT's C0, evaluates every run and the IDM expert, and evaluates CDT's checkpoints
on validation seeds.

What legitimately differs between two runs is left out (``normalized_study``): wall times,
dates, process ids, the git commit, the sha256 of ``torch.save`` bytes, and the temporary
directory, which is written as ``<tmp>``. A change that is meant to change these numbers (new
training code, another simulator version) rewrites the golden file from the text this test
leaves beside the study on failure.

The numbers depend on the CPU kernels torch picks: an AVX2 machine (an AMD EPYC here) trains
weights that differ from an AVX-512 machine's in the last bits, and the tiny policies' episodes
then differ too; an AMD EPYC with AVX-512 differs from the Intel Xeon with AVX-512 that recorded
the first copy. So there is one golden copy per CPU capability and vendor
(``tiny_study.<capability>.<vendor>.txt``: ``torch.backends.cpu.get_cpu_capability()`` and
``/proc/cpuinfo``'s ``vendor_id``), each matched byte for byte. On a machine with no copy,
everything but the numbers and the weight-derived fingerprints must still match a recorded copy
(``masked``), and the test says which file to add.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
import yaml

from fusiondrive.eval.registry import CONSTRAINTS_JSONL, CURVES_JSONL, RESULTS_JSONL, STUDY_FILE
from fusiondrive.pipeline import JOBS_DIR, run_study
from fusiondrive.pipeline.progress import read_progress

pytestmark = pytest.mark.metadrive

GOLDEN_DIR = Path(__file__).with_name("golden")
CAPABILITY = torch.backends.cpu.get_cpu_capability()  # e.g. AVX2, AVX512


def cpu_vendor() -> str:
    """``vendor_id`` of /proc/cpuinfo (e.g. GenuineIntel, AuthenticAMD); "unknown" elsewhere."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("vendor_id"):
                return line.split(":", 1)[1].strip() or "unknown"
    except OSError:
        pass
    return "unknown"


MACHINE = f"{CAPABILITY}.{cpu_vendor()}"
GOLDEN = GOLDEN_DIR / f"tiny_study.{MACHINE}.txt"

SPEC = {
    "name": "golden",
    "dataset": {"preset": "smoke", "episodes": 2},
    "methods": ["bc-safe", "bcq-lag", "cdt", "expert:normal"],
    "seeds": [0],
    "train": {
        "preset": "quick",
        "steps": 4,
        "overrides": {"batch_size": 8, "embed_dim": 16, "n_layers": 1, "encoder_hidden": 16},
    },
    "evaluate": {"settings": ["policy-mismatch"], "episodes": 2},
    "curves": {"methods": ["cdt"], "checkpoints": 2, "episodes": 1},
    "calibrate": {"methods": ["cdt"], "budgets": [0, 1], "episodes": 1},
    "workers": 1,
}
# Wall times and dates, the commit, and torch.save's bytes (the weights' content hash stays).
ROW_NOISE = {
    "train_wall_s",
    "eval_wall_s",
    "env_steps_per_s",
    "recorded_at",
    "git_commit",
    "checkpoint_fingerprint",
}
STATE_NOISE = {"started", "finished", "seconds", "pid"}


def _lines(path: Path, drop: set[str]) -> list[str]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line]
    return [json.dumps({k: v for k, v in row.items() if k not in drop}, sort_keys=True) for row in rows]


def normalized_study(out: Path, tmp: Path) -> str:
    """What the study wrote that must not change with the code's layout, as stable text."""
    sections = []
    for name in (RESULTS_JSONL, CURVES_JSONL, CONSTRAINTS_JSONL):
        sections += [f"== {name}", *_lines(out / name, ROW_NOISE)]
    study = json.loads((out / STUDY_FILE).read_text())
    sections += ["== study.json spec", json.dumps(study["spec"], sort_keys=True)]
    sections += ["== study.json jobs", *(json.dumps(job, sort_keys=True) for job in study["jobs"])]
    for path in sorted((out / JOBS_DIR).glob("*.json")):
        state = json.loads(path.read_text())
        state = {k: v for k, v in state.items() if k not in STATE_NOISE}
        state["output"] = {k: v for k, v in state.get("output", {}).items() if k != "git_commit"}
        sections += [f"== {JOBS_DIR}/{path.name}", json.dumps(state, sort_keys=True)]
    return "\n".join(sections).replace(str(tmp), "<tmp>") + "\n"


# Numbers, and the hex digests derived from weights or from inputs that name them.
_NUMBER = re.compile(r"-?\d+\.\d+(?:e-?\d+)?")
_DIGEST = re.compile(r"(weights:)?[0-9a-f]{16,64}")


def masked(text: str) -> str:
    """``text`` with every decimal number and every hex digest replaced by a placeholder."""
    return _DIGEST.sub("<digest>", _NUMBER.sub("<number>", text))


def test_masking_hides_numbers_and_digests_but_not_structure():
    row = '{"cost": 0.25, "step": 4, "target": "weights:0bf333caa98e6354", "id": "calibrate.cdt-seed0"}'
    assert masked(row) == '{"cost": <number>, "step": 4, "target": "<digest>", "id": "calibrate.cdt-seed0"}'
    assert masked(row) != masked(row.replace('"step": 4', '"step": 5'))


def test_a_small_studys_registry_and_job_states_match_the_golden_copy(tmp_path):
    spec = tmp_path / "golden.yaml"
    spec.write_text(yaml.safe_dump(SPEC))
    out = tmp_path / "study"
    result = run_study(spec, out, workers=1, report=False)
    assert result.exit_code == 0
    text = normalized_study(out, tmp_path)
    actual = out / "normalized.txt"
    if GOLDEN.is_file():
        if text != GOLDEN.read_text():
            actual.write_text(text)
            pytest.fail(f"the study's normalized output differs from {GOLDEN}; this run's is {actual}")
    else:
        recorded = sorted(GOLDEN_DIR.glob("tiny_study.*.txt"))
        assert recorded, f"no golden copy in {GOLDEN_DIR}"
        if masked(text) != masked(recorded[0].read_text()):
            actual.write_text(text)
            pytest.fail(
                f"the study's output differs from {recorded[0]} in more than its numbers; this run's "
                f"is {actual}"
            )
        actual.write_text(text)
        print(f"no golden copy for CPU {MACHINE}, numbers unchecked: add {actual} as {GOLDEN}")
    # Every training and evaluation job reported its progress, to its end; collection none.
    expected = {"train": "4/4 updates", "calibrate": "2/2 episodes", "evaluate": "2/2 episodes"}
    expected["curve"] = "1/1 episodes"
    for job in json.loads((out / STUDY_FILE).read_text())["jobs"]:
        progress = read_progress(out, job["id"])
        if job["kind"] == "collect":
            assert progress is None
        else:
            assert f"{progress['done']}/{progress['total']} {progress['unit']}" == expected[job["kind"]]
