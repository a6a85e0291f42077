"""Maps whose points are stored in spatial (cell) order: do a view's cold point reads shrink? (issue 16)

    python -m research.spatial_order --town /tmp/scale32/5km --out /tmp/scale33-cell/5km

Ingests bench_scale's town (``--town DIR`` holding ``dataset/``) with the cloud put in MapProjector's cell
order first, as maps with ``store_panoramas = false`` are, but with stored panoramas. It then serves the
result exactly as bench_scale does, with ``--cold``. Compare the printed row with bench_scale's row for the
same town: same points, same panoramas, other point ids. The product keeps the input order; this is a probe.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "benchmarks"))


def ingest_cell_ordered(town: Path, out: Path, args: dict) -> dict:
    """bench_scale's ingest of the town, with build_map_database given the cloud in cell order."""
    import bench_scale

    import app.synthetic.demo as demo
    from app.projection.panorama import cell_ordered

    build = demo.build_map_database

    def build_cell_ordered(cloud, *rest, **kwargs):
        return build(cell_ordered(cloud), *rest, **kwargs)

    demo.build_map_database = build_cell_ordered
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "dataset").exists():
        (out / "dataset").symlink_to((town / "dataset").resolve())
    return bench_scale.ingest_size(args, out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--town", required=True, type=Path, help="a bench_scale size folder with dataset/")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--queries", type=int, default=20)
    a = parser.parse_args()
    args = {
        "queries": a.queries,
        "backend": "xfeat",
        "prior_radius": 10.0,
        "interval": 1.0,
        "seed": 0,
        "index_precision": "",
        "set": [],
        "cold": True,
    }
    import bench_scale

    context = multiprocessing.get_context("spawn")
    with context.Pool(1, maxtasksperchild=1) as pool:  # ingest and serve in fresh processes, as bench_scale
        row = pool.apply(ingest_cell_ordered, (a.town, a.out, args))
        row.update(pool.apply(bench_scale.serve_size, (args, a.out)))
    print(json.dumps(row))


if __name__ == "__main__":
    main()
