"""The evaluation report's outputs (text table, top-view plot, JSON), all from the report dict alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app.config import LocalizationConfig, MethodConfig, parse_assignments, resolve_config
from app.evaluation.metrics import ERROR_GATE, RECALL_KS, RECALL_RADIUS_M

# Fine-stage settings the table names when a run changed them.
TABLE_KNOBS = ("stage1_upsample", "max_keypoints", "ransac_threshold_deg", "min_match_score")


def _fmt(value, spec: str = ".3f") -> str:
    return "-" if value is None else format(value, spec)


def _method(options: dict) -> MethodConfig:
    """The method settings of a report's options (preset and overrides, resolved as the run did)."""
    return resolve_config(options.get("preset"), parse_assignments(list(options.get("overrides") or ())))


def _method_line(options: dict) -> str:
    config = _method(options)
    r, loc, projection = config.retrieval, config.localization, config.projection
    default = LocalizationConfig()
    preset = options.get("preset") or "default"
    return (
        f"descriptor {r.descriptor}{' + rerank' if r.rerank else ''}"
        f"{' + pca ' + str(r.pca_dim) if r.pca_dim else ''}"
        f", hec {projection.hec}, equalization {projection.equalization}, heading vote {r.heading_vote}, "
        f"clustering {r.clustering}, two-stage {loc.two_stage}, covisibility filter {loc.covisibility_filter}"
        + "".join(
            f", {name} {getattr(loc, name)}"
            for name in TABLE_KNOBS
            if getattr(loc, name) != getattr(default, name)
        )
        + (f", model {options['model_dir']}" if options.get("model_dir") else "")
        + (", stored map features" if loc.stored_map_features else "")
        + (f", preset {preset}" if preset != "default" else "")
    )


def format_table(report: dict) -> str:
    """The report as a text table: summary, then one row per query."""
    s = report["settings"]
    o = s["options"]
    prior = f"{o['prior_radius_m']:g} m" if o["prior_radius_m"] else "none"
    lines = [
        (
            f"sequence {s['sequence']}: map frames {o['map_frames']} ({s['map_database']['n_panoramas']} "
            f"panoramas), queries {o['query_frames']} camera {o['camera']}, backend {s['backend']}, "
            f"prior {prior}"
        ),
        _method_line(o),
        "",
        "Recall@K (< 5 m)   " + "  ".join(f"K={k:<4}" for k in RECALL_KS),
        "                   " + "  ".join(f"{report['recall_at_k'][str(k)]:<6.3f}" for k in RECALL_KS),
    ]
    if "rr" in report:
        rr = report["rr"]
        lines += [
            "",
            f"queries {report['n_queries']}, localized {report['n_localized']}, "
            f"inside 3 m/5 deg {report['n_inside_3m_5deg']}",
            "RR  " + "  ".join(f"{name}: {value:.3f}" for name, value in rr.items()),
            (
                f"errors inside 3 m/5 deg: rmse {_fmt(report['rmse_m'])} m, "
                f"mse {_fmt(report['mse_m2'])} m^2, mae {_fmt(report['mae_m'])} m, "
                f"max {_fmt(report['max_m'])} m"
            ),
            (
                f"latency per query: p50 {_fmt(report['latency_ms']['p50'], '.0f')} ms, "
                f"p95 {_fmt(report['latency_ms']['p95'], '.0f')} ms"
            ),
        ]
        if "track" in report:
            track = report["track"]
            lines.append(
                f"tracking: {track['n_tracked']} tracked, {track['n_lost']} lost, latency p50 "
                f"{_fmt(track['latency_ms']['p50'], '.0f')} ms, "
                f"p95 {_fmt(track['latency_ms']['p95'], '.0f')} ms, RR "
                + "  ".join(f"{name}: {_fmt(value)}" for name, value in track["rr"].items())
            )
        lines += [
            "",
            (
                f"{'frame':>5} {'rank':>4} {'status':<14} {'reason':<16} {'t_err m':>8} {'r_err deg':>9} "
                f"{'inliers':>7} {'corr':>5} {'ms':>6}"
            ),
        ]
        for r in report["queries"]:
            lines.append(
                f"{r['frame']:>5} {_fmt(r['first_correct_rank'], 'd'):>4} {r['status']:<14} "
                f"{r['reason'] or '':<16} "
                f"{_fmt(r['t_err_m'], '.2f'):>8} {_fmt(r['r_err_deg'], '.2f'):>9} {r['inliers']:>7} "
                f"{r['n_correspondences']:>5} {r['latency_ms']:>6.0f}"
                + (" tracked" if r.get("mode") == "tracking" else "")
            )
    return "\n".join(lines)


def plot_positions(report: dict, path: Path) -> Path:
    """Top view of ground-truth vs estimated camera positions (and the panoramas) as a PNG."""
    import matplotlib.pyplot as plt

    figure = trajectory_figure(report)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def trajectory_figure(report: dict):
    """plot_positions' figure: panoramas, ground truth, estimates (green inside the gate) and misses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    up = np.asarray(report["up"])
    panoramas = np.asarray(report["map_positions"])
    # Axes of the top view: the map's first-to-last panorama direction and its left, both horizontal.
    forward = panoramas[-1] - panoramas[0] if len(panoramas) > 1 else np.zeros(3)
    forward = forward - up * (forward @ up)
    if np.linalg.norm(forward) < 1e-9:
        forward = np.cross(up, [0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.cross(up, [1.0, 0.0, 0.0])
    forward = forward / np.linalg.norm(forward)
    left = np.cross(up, forward)
    basis = np.stack([forward, left])

    def top(points) -> np.ndarray:
        return np.asarray(points, np.float64).reshape(-1, 3) @ basis.T

    figure, axes = plt.subplots(figsize=(10, 4.5))
    panorama_xy = top(panoramas)
    axes.scatter(panorama_xy[:, 0], panorama_xy[:, 1], s=8, c="0.7", label="map panoramas")
    queries = report["queries"]
    truth = top([q["gt_position"] for q in queries])
    axes.scatter(
        truth[:, 0], truth[:, 1], s=28, facecolors="none", edgecolors="tab:blue", label="ground truth"
    )
    every = max(1, len(queries) // 40)  # at most ~40 frame labels
    for k, (q, (x, y)) in enumerate(zip(queries, truth, strict=True)):
        if k % every == 0:
            axes.annotate(
                str(q["frame"]),
                (x, y),
                xytext=(3, 3),
                textcoords="offset points",
                fontsize=6,
                color="tab:blue",
            )
    retrieval_only = "rr" not in report
    key = "top1_position" if retrieval_only else "est_position"
    estimated = [q for q in queries if q.get(key) is not None]
    for q in estimated:
        gt, est = top(q["gt_position"])[0], top(q[key])[0]
        if retrieval_only:
            good = np.linalg.norm(np.subtract(q[key], q["gt_position"])) < RECALL_RADIUS_M
        else:
            good = q["t_err_m"] < ERROR_GATE[0] and q["r_err_deg"] < ERROR_GATE[1]
        axes.plot([gt[0], est[0]], [gt[1], est[1]], color="tab:green" if good else "tab:red", lw=0.8)
        axes.scatter(est[0], est[1], marker="x", s=24, color="tab:green" if good else "tab:red")
    what = "top-1 panorama" if retrieval_only else "estimate"
    limit = "< 5 m" if retrieval_only else "inside 3 m / 5 deg"
    axes.scatter([], [], marker="x", color="tab:green", label=f"{what} {limit}")
    axes.scatter([], [], marker="x", color="tab:red", label=f"{what} outside")
    missing = [q for q in queries if q.get(key) is None]
    if missing:
        missing_xy = top([q["gt_position"] for q in missing])
        axes.scatter(
            missing_xy[:, 0],
            missing_xy[:, 1],
            s=28,
            marker="o",
            color="tab:orange",
            label="not localized" if not retrieval_only else "no panorama retrieved",
        )
    axes.set_xlabel("along the map's first-to-last panorama direction (m)")
    axes.set_ylabel("left (m)")
    axes.set_aspect("equal", adjustable="datalim")
    name = Path(report["settings"]["sequence"]).name
    if retrieval_only:
        title = f"{name}: retrieval only, Recall@1 {report['recall_at_k']['1']:.2f} (top-1 panorama < 5 m)"
    else:
        title = (
            f"{name}: {len(estimated)}/{report['n_queries']} localized, "
            f"RR 1m/3deg {report['rr']['1m_3deg']:.2f}"
        )
    axes.set_title(title)
    axes.legend(loc="best", fontsize=8)
    figure.tight_layout()
    return figure


def _to_json(value):
    if isinstance(value, dict):
        return {k: _to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_json(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_report(report: dict, json_path: Path) -> tuple[Path, Path]:
    """Write the JSON report and the position plot next to it (same name, .png)."""
    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(_to_json(report), indent=2))
    return json_path, plot_positions(report, json_path.with_suffix(".png"))
