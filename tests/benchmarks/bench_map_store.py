"""What an S3 map store costs: publishing a built map database to the bucket, a replica's first fetch of it
(the wait before a cold replica's first answer on that map), and a re-fetch after one file changed (an
adaptation elsewhere: the unchanged files are hard-linked, not fetched).

python3 tests/benchmarks/bench_map_store.py --map-dir DIR   # DIR holds db/ (e.g. bench_scale's --out DIR/1km)
       [--endpoint http://host:port --bucket B]               # an existing store (default: a throwaway Swift)

Without --endpoint it starts Debian's OpenStack Swift with s3api on loopback (tests/s3_server.py), so the
figures are this machine's disk and loopback, not a network's. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: s3_server


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--map-dir", required=True, help="a map directory holding db/")
    parser.add_argument("--endpoint", default=None)
    parser.add_argument("--bucket", default=None)
    args = parser.parse_args()

    from app.storage.jobs import list_map_files
    from app.storage.mapstore import S3MapStore, fetch_database, publish_database

    server = None
    if args.endpoint is None:
        from s3_server import SwiftS3Server

        server = SwiftS3Server().start()
        os.environ.update({k: v for k, v in server.environment("x").items() if k.startswith("AWS_")})
        endpoint = server.endpoint_url
    else:
        endpoint = args.endpoint
    bucket = args.bucket or f"bench-{uuid.uuid4().hex[:8]}"
    work = Path(tempfile.mkdtemp(prefix="bench-map-store-"))
    try:
        store = S3MapStore(f"s3://{bucket}/bench", endpoint)
        store.ensure_bucket()
        source = work / "built"
        shutil.copytree(Path(args.map_dir) / "db", source / "db")
        started = time.perf_counter()
        records = list_map_files(source)
        checksum_s = time.perf_counter() - started
        total_mb = sum(r.size_bytes for r in records) / 2**20

        started = time.perf_counter()
        publish_database(store, "m", source, records)
        publish_s = time.perf_counter() - started

        replica = work / "replica"
        started = time.perf_counter()
        fetch_database(store, "m", replica, records)
        fetch_s = time.perf_counter() - started

        changed = max(records, key=lambda r: r.size_bytes)  # an adaptation rewrites the large feature files
        # another size, so list_map_files hashes it instead of trusting the manifest's entry
        (source / changed.path).write_bytes((source / changed.path).read_bytes()[::-1] + b"adapted")
        new_records = list_map_files(source)
        publish_database(store, "m", source, new_records)
        started = time.perf_counter()
        fetch_database(store, "m", replica, new_records)
        refetch_s = time.perf_counter() - started
        deleted = store.delete("m")
        print(
            json.dumps(
                {
                    "files": len(records),
                    "map_mb": round(total_mb, 1),
                    "checksums_s": round(checksum_s, 2),
                    "publish_s": round(publish_s, 2),
                    "publish_mb_s": round(total_mb / publish_s, 1),
                    "first_fetch_s": round(fetch_s, 2),
                    "fetch_mb_s": round(total_mb / fetch_s, 1),
                    "refetch_one_changed_s": round(refetch_s, 2),
                    "changed_mb": round(changed.size_bytes / 2**20, 1),
                    "objects_deleted": deleted,
                    "store": "throwaway Swift on loopback" if server else endpoint,
                }
            )
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if server is not None:
            server.stop()


if __name__ == "__main__":
    main()
