"""A queue worker (``lidar-reloc worker``) whose adaptation trainer is adaptation_server.py's stand-in, so
that adaptation through the scaled deployment runs on machines without torch. Run as
``adaptation_worker.py --data-dir D`` with the service environment (LIDAR_RELOC_DATABASE_URL: PostgreSQL)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from adaptation_server import standin_trainer

from app.api.commands import run_queue_worker
from app.settings import load_settings


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data-dir", type=Path, required=True)
    args = parser.parse_args()
    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not run_queue_worker(load_settings(data_dir=args.data_dir, no_worker=True), standin_trainer):
        sys.exit("the worker needs PostgreSQL")


if __name__ == "__main__":
    main()
