"""Slow and stalled clients (slowloris) against a real server with 1 s read deadlines: a connection that
sends nothing, one that drips its headers, and one that stops in the middle of its body are closed; a body
that keeps coming is not; a second concurrent upload beyond the limit is answered 503 at once; the server
answers normally throughout."""

from __future__ import annotations

import contextlib
import socket
import time

import httpx
import pytest
from service_server import OPERATOR_KEY, ServerProcess, service_env

CLOSED_WITHIN_S = 8.0  # deadlines are 1 s: generous against a loaded machine, never reached when it works


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    env = service_env(header_timeout_s=1, body_idle_timeout_s=1, max_concurrent_uploads=1)
    process = ServerProcess(tmp_path_factory.mktemp("slow") / "data", env).start()
    yield process
    process.stop()


def connect(server) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=CLOSED_WITHIN_S)
    return sock


def closed_by_server(sock: socket.socket, drip: bytes = b"", every_s: float = 0.3) -> bool:
    """True when the server closes the connection within CLOSED_WITHIN_S (sending ``drip`` every every_s)."""
    deadline = time.monotonic() + CLOSED_WITHIN_S
    sock.settimeout(every_s)
    while time.monotonic() < deadline:
        try:
            if sock.recv(65536) == b"":
                return True
        except TimeoutError:
            pass
        except ConnectionResetError:
            return True
        if drip:
            try:
                sock.sendall(drip)
            except (BrokenPipeError, ConnectionResetError):
                return True
    return False


def upload_head(length: int) -> bytes:
    return (
        f"POST /v1/maps HTTP/1.1\r\nHost: test\r\nAuthorization: Bearer {OPERATOR_KEY}\r\n"
        f"Content-Type: multipart/form-data; boundary=xyz\r\nContent-Length: {length}\r\n\r\n"
    ).encode()


def test_a_connection_that_sends_nothing_is_closed(server):
    with connect(server) as sock:
        assert closed_by_server(sock)


def test_dripped_headers_are_closed_at_the_header_deadline(server):
    with connect(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: test\r\n")
        assert closed_by_server(sock, drip=b"X")  # one byte every 0.3 s does not move the deadline


def test_a_body_that_stops_is_closed_and_one_that_keeps_coming_is_not(server):
    with connect(server) as stalled:
        stalled.sendall(upload_head(100_000) + b"--xyz\r\n")
        assert closed_by_server(stalled)
    with connect(server) as steady:
        steady.sendall(upload_head(100_000) + b"--xyz\r\n")
        started = time.monotonic()
        steady.settimeout(0.3)
        while time.monotonic() - started < 2.5:  # 2.5 x the idle deadline, a chunk every 0.3 s
            steady.sendall(b"x" * 64)
            with contextlib.suppress(TimeoutError):
                assert steady.recv(1) != b"", "the server closed a body that kept coming"
        # While it is still uploading, a second upload is refused at once (max_concurrent_uploads = 1).
        second = httpx.post(
            f"{server.url}/v1/maps",
            headers={"Authorization": f"Bearer {OPERATOR_KEY}"},
            files={"cloud": ("c.pcd", b"x")},
            timeout=5,
        )
        assert second.status_code == 503 and second.json()["code"] == "overloaded"
        assert second.headers["retry-after"]
    assert httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200


def test_kept_alive_connections_still_serve_several_requests(server):
    with httpx.Client(base_url=server.url, timeout=5) as client:
        for _ in range(3):
            assert client.get("/healthz").status_code == 200
            time.sleep(0.3)
