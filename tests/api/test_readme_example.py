"""The README's end-to-end example on the KITTI sample, run as written: its Python block (under "Example: the
KITTI sample, end to end") against a real server on the default feature backend and model, after the
`lidar-reloc ingest-kitti` step it starts from. It must localize (issue 17)."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from tests.api.service_server import OPERATOR_KEY, REPO_ROOT, ServerProcess, service_env

SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
KITTI = SHARED_DATA / "kitti-odom04"
EXAMPLE_HEADING = "### Example: the KITTI sample, end to end"

pytestmark = pytest.mark.skipif(
    not (KITTI / "poses.txt").is_file(), reason="KITTI sample absent (../shared/data/kitti-odom04)"
)


def readme_python_example() -> str:
    readme = (REPO_ROOT / "README.md").read_text()
    assert EXAMPLE_HEADING in readme, f"README.md lost its heading {EXAMPLE_HEADING!r}"
    section = readme.split(EXAMPLE_HEADING, 1)[1].split("\n### ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.DOTALL)
    assert blocks, "no python block under the README's KITTI example"
    return blocks[0]


def readme_ingest_frames() -> str:
    section = (REPO_ROOT / "README.md").read_text().split(EXAMPLE_HEADING, 1)[1]
    match = re.search(r"lidar-reloc ingest-kitti \S+ --frames (\S+) --out /tmp/odom04", section)
    assert match, (
        "the README's example no longer starts with `lidar-reloc ingest-kitti ... --out /tmp/odom04`"
    )
    return match.group(1)


def test_readme_python_example_localizes(tmp_path):
    out = tmp_path / "odom04"
    subprocess.run(
        [sys.executable, "-m", "app.cli", "ingest-kitti", str(KITTI), "--frames", readme_ingest_frames(),
         "--out", str(out)],
        cwd=REPO_ROOT, check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    env = service_env(backend="xfeat", threads=2)  # the service's default backend (and its default model)
    server = ServerProcess(tmp_path / "data", env=env).start()
    try:
        code = readme_python_example()
        for old, new in (
            ("http://127.0.0.1:8000", server.url),
            ("<operator key>", OPERATOR_KEY),
            ("/tmp/odom04", str(out)),
            ("../shared/data", str(SHARED_DATA)),
        ):
            assert old in code, f"the README's python example no longer contains {old!r}"
            code = code.replace(old, new)
        run = subprocess.run(
            [sys.executable, "-c", code],
            check=False,
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=900,
        )  # as a user runs it: a fresh interpreter in the repository
    finally:
        server.stop()
    assert run.returncode == 0, f"the README example failed:\n{run.stderr[-4000:]}\n{server.log()}"
    line = run.stdout.strip()
    assert line.split()[:1] == ["localized"], f"the README example printed {line!r}\n{server.log()}"
