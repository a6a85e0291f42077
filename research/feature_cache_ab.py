"""The map-window feature cache, A/B in one process (issue 15): every query is answered by a relocalizer
without the cache and by one with it, the first of the two alternating, and the answers must agree.

    python -m research.feature_cache_ab ../shared/data/kitti-odom04 [--track]

The queries are ``evaluate --camera 2 --prior-radius 10``'s (the odd frames), or with --track every frame
tracked from the first frame's true pose. Prints the median matching and total time of each relocalizer,
then one JSON object (those medians, RR) on the last line.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
from pathlib import Path
from typing import Annotated

import typer

from app.evaluation.runner import EvaluationOptions, evaluate_kitti
from app.localization.pipeline import Relocalizer

CACHE_DIR = Path.home() / ".cache" / "lidar-reloc" / "evaluate"


class CachedAndFresh:
    """Answers each query twice, without and with the cache (the order alternates); returns the cached."""

    def __init__(self, db, backend, localization, retrieval) -> None:
        fresh = dataclasses.replace(localization, map_feature_cache=0)
        self.relocalizers = {
            "without": Relocalizer(db, backend, fresh, retrieval),
            "with": Relocalizer(db, backend, localization, retrieval),
        }
        self.retriever = self.relocalizers["with"].retriever
        self.timings: dict[str, list[dict]] = {"without": [], "with": []}

    def relocalize_detailed(self, image, camera, prior, earlier=()):  # noqa: ARG002  (evaluate's interface)
        names = ["without", "with"] if len(self.timings["with"]) % 2 == 0 else ["with", "without"]
        answers = {}
        for name in names:
            answers[name] = self.relocalizers[name].relocalize_detailed(image, camera, prior)
            self.timings[name].append(answers[name][0].timings_ms)
        a, b = answers["without"][0], answers["with"][0]
        if (a.status, a.inliers, a.n_correspondences) != (b.status, b.inliers, b.n_correspondences):
            raise AssertionError(f"cached answer {b.status} {b.inliers} against {a.status} {a.inliers}")
        return answers["with"]


def main(
    sequence: Path,
    track: Annotated[bool, typer.Option(help="track every frame from the first one's true pose")] = False,
) -> None:
    made: list[CachedAndFresh] = []

    def factory(*args) -> CachedAndFresh:
        made.append(CachedAndFresh(*args))
        return made[-1]

    tracking = {"query_frames": "1:51:1", "track": True, "track_from_truth": True} if track else {}
    options = EvaluationOptions(camera=2, prior_radius_m=10.0, cache_dir=CACHE_DIR, **tracking)
    report = evaluate_kitti(sequence, options, log=print, make_relocalizer=factory)
    both = made[0]
    cache = both.relocalizers["with"].map_features
    keys = ("matching", "total")
    summary = {
        name: {key: round(statistics.median(t.get(key, 0.0) for t in timings), 1) for key in keys}
        for name, timings in both.timings.items()
    }
    for name, medians in summary.items():
        print(f"{name} the cache: matching p50 {medians['matching']} ms, total p50 {medians['total']} ms")
    hits = {"hits": cache.hits, "misses": cache.misses} if cache is not None else None
    print(json.dumps({"p50_ms": summary, "cache": hits, "rr": report["rr"]}))


if __name__ == "__main__":
    typer.run(main)
