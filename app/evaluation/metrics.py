"""The paper's metrics over per-query records (Recall@K, RR, errors, latency), shared so numbers compare."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.evaluation.records import QueryRecord

RECALL_KS = (1, 5, 10, 30, 50)
RECALL_RADIUS_M = (
    5.0  # a retrieved candidate is correct when its projection position is this close to the truth
)
RR_THRESHOLDS = {"0.5m_1deg": (0.5, 1.0), "1m_3deg": (1.0, 3.0), "3m_5deg": (3.0, 5.0)}
ERROR_GATE = (3.0, 5.0)  # position-error statistics over the queries inside 3 m / 5 deg


def first_correct_rank(ranked, truth: np.ndarray) -> int | None:
    """1-based rank of the first candidate within RECALL_RADIUS_M of the true position, None if none."""
    for rank, candidate in enumerate(ranked, start=1):
        if np.linalg.norm(np.asarray(candidate.position) - truth) < RECALL_RADIUS_M:
            return rank
    return None


def summarize(records: Sequence[QueryRecord], retrieval_only: bool) -> dict:
    """Recall@K; unless ``retrieval_only`` also RR, errors inside ERROR_GATE and latency percentiles."""
    n = len(records)
    ranks = [r.first_correct_rank for r in records]
    metrics: dict = {
        "n_queries": n,
        "recall_at_k": {
            str(k): (sum(1 for x in ranks if x is not None and x <= k) / n if n else 0.0) for k in RECALL_KS
        },
    }
    fused = [r for r in records if r.sequence_fused]
    if fused:  # streamed queries: Recall@K of the rankings fused with earlier frames, over those queries
        metrics["sequence_recall_at_k"] = {
            "n_queries": len(fused),
            **{
                str(k): sum(1 for r in fused if r.sequence_rank is not None and r.sequence_rank <= k)
                / len(fused)
                for k in RECALL_KS
            },
        }
    if retrieval_only:
        return metrics
    answers = [r.answer for r in records if r.answer is not None]
    if len(answers) != n:
        raise ValueError("summarize: records without a fine-stage answer need retrieval_only=True")
    t = np.array([a.t_err_m if a.t_err_m is not None else np.inf for a in answers])
    rot = np.array([a.r_err_deg if a.r_err_deg is not None else np.inf for a in answers])
    metrics["n_localized"] = sum(1 for r in records if r.localized)
    metrics["rr"] = {
        name: float(np.mean((t < tt) & (rot < rt))) if n else 0.0 for name, (tt, rt) in RR_THRESHOLDS.items()
    }
    inside = t[(t < ERROR_GATE[0]) & (rot < ERROR_GATE[1])]
    metrics["n_inside_3m_5deg"] = len(inside)
    has = len(inside) > 0
    metrics["rmse_m"] = float(np.sqrt(np.mean(inside**2))) if has else None
    metrics["mse_m2"] = float(np.mean(inside**2)) if has else None
    metrics["mae_m"] = float(np.mean(inside)) if has else None
    metrics["max_m"] = float(np.max(inside)) if has else None
    latencies = np.array([r.latency_ms for r in records])
    metrics["latency_ms"] = {
        "p50": float(np.percentile(latencies, 50)) if n else None,
        "p95": float(np.percentile(latencies, 95)) if n else None,
    }
    return metrics


def track_summary(records: Sequence[QueryRecord]) -> dict:
    """evaluate --track's figures over the tracking-mode queries: n_tracked, n_lost, latency, RR."""
    tracked = [r for r in records if r.tracked]
    metrics = summarize(tracked, retrieval_only=False) if tracked else None
    return {
        "n_tracked": sum(1 for r in tracked if r.localized),
        "n_lost": sum(1 for r in tracked if not r.localized),
        "latency_ms": metrics["latency_ms"] if metrics else {"p50": None, "p95": None},
        "rr": metrics["rr"] if metrics else dict.fromkeys(RR_THRESHOLDS),
    }
