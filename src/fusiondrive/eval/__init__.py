"""fusiondrive.eval: online evaluation, the paper's metrics and the report.

``evaluate(target, setting, episodes, start_seed, ...)`` runs and writes one evaluation
(docs/evaluation.md); ``build_report(inputs, out)`` turns evaluations and runs into tables and
figures. The demo and studies (whole pipelines) are one floor up, in ``fusiondrive.pipeline``.
Heavy modules load on first use.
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
    "safety_metrics",
]
