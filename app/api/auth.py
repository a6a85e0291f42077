"""API keys (``Authorization: Bearer <key>``) with roles operator ⊇ robot, stored as SHA-256 digests."""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from app.api.limits import ADAPTATION_PATH


class Role(str, Enum):
    robot = "robot"
    operator = "operator"

    def allows(self, needed: Role) -> bool:
        return self is Role.operator or needed is Role.robot


class KeyConfigError(ValueError):
    """A malformed API key entry (names the entry, never the key)."""


@dataclass(frozen=True)
class StoredKey:
    role: Role
    digest: bytes  # sha256 of the key


def hash_key(key: str) -> str:
    """Hex SHA-256 of a key (a keys file may hold it instead of the key)."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def _parse_entry(entry: str, where: str) -> StoredKey:
    role_name, sep, secret = entry.strip().partition(":")
    if not sep or not secret:
        raise KeyConfigError(f"{where}: expected role:key, got an entry without ':'")
    try:
        role = Role(role_name.strip())
    except ValueError:
        raise KeyConfigError(f"{where}: unknown role {role_name.strip()!r} (operator or robot)") from None
    if secret.startswith("sha256:"):
        hex_digest = secret.removeprefix("sha256:").strip().lower()
        try:
            digest = bytes.fromhex(hex_digest)
        except ValueError:
            digest = b""
        if len(digest) != 32:
            raise KeyConfigError(f"{where}: sha256: entry must hold 64 hex digits")
        return StoredKey(role, digest)
    if len(secret) < 8:
        raise KeyConfigError(f"{where}: key for role {role.value} is shorter than 8 characters")
    return StoredKey(role, hashlib.sha256(secret.encode("utf-8")).digest())


class KeyStore:
    """The configured key digests; empty means authentication is off (loopback only)."""

    def __init__(self, keys: list[StoredKey]) -> None:
        self._keys = list(keys)

    @classmethod
    def from_config(cls, env_value: str, keys_file: Path | None) -> KeyStore:
        """Keys from ``LIDAR_RELOC_API_KEYS`` ("role:key,role:key") plus an optional keys file."""
        keys = [
            _parse_entry(entry, f"LIDAR_RELOC_API_KEYS entry {i + 1}")
            for i, entry in enumerate(env_value.split(","))
            if entry.strip()
        ]
        if keys_file is not None:
            try:
                lines = Path(keys_file).read_text(encoding="utf-8").splitlines()
            except OSError as exc:
                raise KeyConfigError(f"{keys_file}: cannot read keys file ({exc.strerror})") from None
            for number, line in enumerate(lines, start=1):
                line = line.split("#", 1)[0].strip()
                if line:
                    keys.append(_parse_entry(line, f"{keys_file}:{number}"))
        return cls(keys)

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def role_of(self, presented: str) -> Role | None:
        """Role of a presented key, or None; compares every stored digest (no early exit)."""
        digest = hashlib.sha256(presented.encode("utf-8")).digest()
        found: Role | None = None
        for stored in self._keys:
            if hmac.compare_digest(digest, stored.digest) and found is not Role.operator:
                found = stored.role
        return found


OPEN_PATHS = frozenset(
    {"/healthz", "/readyz", "/metrics", "/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"}
)


def required_role(method: str, path: str) -> Role | None:
    """The access policy: map writes need operator, the rest of /v1 robot; everything else is open."""
    if path in OPEN_PATHS or not path.startswith("/v1/"):
        return None
    if method in ("DELETE", "PATCH") or (
        method == "POST" and (path.rstrip("/") == "/v1/maps" or ADAPTATION_PATH.match(path))
    ):
        return Role.operator
    return Role.robot


def _bearer_token(headers: list[tuple[bytes, bytes]]) -> str | None:
    for name, value in headers:
        if name.lower() == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            return token.strip() if scheme.lower() == "bearer" and token.strip() else None
    return None


class AuthMiddleware:
    """401/403 before the request body is read, so an unauthenticated client cannot push a large upload."""

    def __init__(self, app, keys: KeyStore) -> None:
        self.app, self.keys = app, keys

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or not self.keys.enabled:
            await self.app(scope, receive, send)
            return
        needed = required_role(scope.get("method", "GET"), scope["path"])
        if needed is None:
            await self.app(scope, receive, send)
            return
        token = _bearer_token(scope.get("headers") or [])
        role = self.keys.role_of(token) if token else None
        if role is None:
            message = "missing Authorization: Bearer <key>" if token is None else "unknown API key"
            await _deny(send, 401, "unauthorized", message, {b"www-authenticate": b"Bearer"})
            return
        if not role.allows(needed):
            await _deny(
                send, 403, "forbidden", f"this route needs the {needed.value} role, the key is {role.value}"
            )
            return
        scope.setdefault("state", {})["role"] = role.value
        await self.app(scope, receive, send)


async def _deny(send, status: int, code: str, message: str, extra: dict[bytes, bytes] | None = None) -> None:
    import json

    body = json.dumps({"code": code, "message": message}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    headers += list((extra or {}).items())
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
