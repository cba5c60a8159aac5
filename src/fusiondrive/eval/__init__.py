"""fusiondrive.eval: online evaluation, the paper's metrics, the report and the demo.

``evaluate(target, setting, episodes, start_seed, ...)`` runs and writes one evaluation
(docs/evaluation.md); ``build_report(inputs, out)`` turns evaluations and runs into tables and
figures; ``run_demo(out)`` runs the whole quick pipeline. Heavy modules load on first use.
"""

from fusiondrive.eval.evaluate import (
    DYNAMICS_DENSITY_FACTOR,
    SCHEMA_VERSION,
    SETTINGS,
    evaluate,
    load_evaluation,
)
from fusiondrive.eval.metrics import SAFETY_METRICS, EpisodeRecord, aggregate, combine_seeds, safety_metrics


def build_report(*args, **kwargs):
    """See ``fusiondrive.eval.report.build_report`` (imported lazily: it pulls in matplotlib)."""
    from fusiondrive.eval.report import build_report as _build_report

    return _build_report(*args, **kwargs)


def run_demo(*args, **kwargs):
    """See ``fusiondrive.eval.demo.run_demo``."""
    from fusiondrive.eval.demo import run_demo as _run_demo

    return _run_demo(*args, **kwargs)


__all__ = [
    "DYNAMICS_DENSITY_FACTOR",
    "SAFETY_METRICS",
    "SCHEMA_VERSION",
    "SETTINGS",
    "EpisodeRecord",
    "aggregate",
    "build_report",
    "combine_seeds",
    "evaluate",
    "load_evaluation",
    "run_demo",
    "safety_metrics",
]
