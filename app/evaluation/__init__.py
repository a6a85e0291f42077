"""``lidar-reloc evaluate``: relocalize a KITTI-layout sequence's camera images in a map of its scans.

Reports Recall@K (candidate < 5 m from the true position), RR at (0.5 m, 1 deg), (1 m, 3 deg), (3 m, 5 deg),
errors inside 3 m / 5 deg and latency. Modules: records, metrics, runner, report, cli.
"""

from app.evaluation.cli import cache_line, evaluate_command, register
from app.evaluation.metrics import (
    ERROR_GATE,
    RECALL_KS,
    RECALL_RADIUS_M,
    RR_THRESHOLDS,
    first_correct_rank,
    summarize,
    track_summary,
)
from app.evaluation.records import QueryRecord, ScoredAnswer, TopCandidate, score_result
from app.evaluation.report import format_table, plot_positions, trajectory_figure, write_report
from app.evaluation.runner import (
    ODOMETRY_NOISE,
    TRACK_HEADING_TOLERANCE_DEG,
    TRACK_RADIUS_M,
    EvaluationOptions,
    code_fingerprint,
    default_cache_dir,
    evaluate_kitti,
    initial_track,
    map_database_config,
    method_config,
    odometry_with_noise,
    open_map_database,
    perturbed_prior,
    read_query_image,
    retrieval_config,
    tracking_guess,
    up_direction,
)

__all__ = [
    "ERROR_GATE",
    "ODOMETRY_NOISE",
    "RECALL_KS",
    "RECALL_RADIUS_M",
    "RR_THRESHOLDS",
    "TRACK_HEADING_TOLERANCE_DEG",
    "TRACK_RADIUS_M",
    "EvaluationOptions",
    "QueryRecord",
    "ScoredAnswer",
    "TopCandidate",
    "cache_line",
    "code_fingerprint",
    "default_cache_dir",
    "evaluate_command",
    "evaluate_kitti",
    "first_correct_rank",
    "format_table",
    "initial_track",
    "map_database_config",
    "method_config",
    "odometry_with_noise",
    "open_map_database",
    "perturbed_prior",
    "plot_positions",
    "read_query_image",
    "register",
    "retrieval_config",
    "score_result",
    "summarize",
    "track_summary",
    "tracking_guess",
    "trajectory_figure",
    "up_direction",
    "write_report",
]
