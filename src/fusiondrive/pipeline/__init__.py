"""The top floor: whole pipelines over collect -> train -> evaluate -> report (docs/study.md).

``fusiondrive study run SPEC --out DIR`` runs a *study*: a dataset (a collect preset, or an
existing directory), methods x training seeds trained on it, every (run, setting) evaluated on
test seeds, validation-seed checkpoint curves, then the results registry
(``DIR/results.jsonl`` / ``results.csv``) and the report built from it.

Every unit of work is a *job* with an id, a directory of its own and a state file
``DIR/jobs/<id>.json``. A job is trusted as finished only if its state says ``done`` *and* the
hash of its inputs (dataset fingerprint, config hash, code version, the fingerprint of the
checkpoint it evaluates, its seeds) still matches; otherwise it runs again, from scratch (or,
for an interrupted training with unchanged inputs, from its last checkpoint). So a study can
be killed anywhere (SIGKILL included) and rerun with the same command: it redoes nothing that
finished and only what depends on a changed input. A failing job is recorded with its one-line
error and does not stop the others; jobs that depend on it are marked blocked.

Jobs run on ``fusiondrive.executor``: local worker processes (``--workers N``; each training job
single-threaded) or Ray actors (``--backend ray --address HOST:PORT``).

The modules, in the order a study passes through them:

- ``spec``: read and check a study spec (``load_spec``, ``parse_spec``) -> ``StudySpec``
- ``plan``: the jobs, their dependencies and time estimates (``make_plan``)
- ``jobs``: job state files, input hashes, and whether a finished job is still trusted
- ``runners``: what each kind of job does in a worker (``run_job``)
- ``progress``: a running job's progress file, which ``study status`` shows
- ``study``: the stage loop (``run_study``) and ``study_status``
- ``registry_io``: the registry from the finished jobs, and ``study import``
- ``demo``: ``fusiondrive demo`` (``run_demo``) and its verdict line
- ``cli``: the commands (``register``)
"""

from fusiondrive.pipeline.cli import register
from fusiondrive.pipeline.demo import DemoConfig, DemoPaths, demo_verdict, run_demo
from fusiondrive.pipeline.jobs import JOBS_DIR
from fusiondrive.pipeline.plan import make_plan
from fusiondrive.pipeline.registry_io import import_evaluations
from fusiondrive.pipeline.spec import BUILTIN_SPECS, TEST_SEED_START, StudySpec, load_spec, parse_spec
from fusiondrive.pipeline.study import run_study, study_status

__all__ = [
    "BUILTIN_SPECS",
    "JOBS_DIR",
    "TEST_SEED_START",
    "DemoConfig",
    "DemoPaths",
    "StudySpec",
    "demo_verdict",
    "import_evaluations",
    "load_spec",
    "make_plan",
    "parse_spec",
    "register",
    "run_demo",
    "run_study",
    "study_status",
]
