"""Who may call: API keys from ``DBSTEREO_API_KEYS_FILE`` (off when unset), each with a name, the
sha256 of its secret, and its limits (requests in flight, a rate with a burst), checked by the
request guard before any body is read.

Why here and not in the platform: a fleet's backend reaches the service across a network and
shares it with other teams; without keys one client could fill the queue for all, and anyone
could read ``/metrics`` or the rigs' calibrations. The file holds hashes only, so a leaked file
leaks no key; a presented key is hashed and compared with every record in constant time. Keys
are read again when the file changes (checked at most once a second) or on SIGHUP, without a
restart. Logs and metrics carry a key's name, never the key.

File format (JSON)::

    {"keys": [{"name": "fleet-a", "sha256": "<hex of sha256(key)>", "max_in_flight": 8,
               "rate_per_s": 20, "burst": 40, "metrics": false}]}

``python -m service.access NAME`` prints a new random key and the record for it.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import re
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("dbstereo.service")

# Reachable without a key: what load balancers and orchestrators probe.
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"})
# A key's name is a metrics label and a log field: short, and from a fixed alphabet.
KEY_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")
MAX_KEYS = 1000
RELOAD_CHECK_S = 1.0


@dataclass
class Key:
    """One key's record and its live counters (in flight, the rate's token bucket)."""

    name: str
    digest: bytes  # sha256 of the key
    max_in_flight: int = 8
    rate_per_s: float = 20.0
    burst: float = 40.0
    metrics: bool = False  # may read /metrics
    in_flight: int = 0
    tokens: float = field(default=0.0)
    refilled: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.tokens = self.burst

    def take(self, now: float) -> float:
        """0 if a request may start now (a token taken), else the seconds until one is free."""
        self.tokens = min(self.burst, self.tokens + (now - self.refilled) * self.rate_per_s)
        self.refilled = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return 0.0
        return (1.0 - self.tokens) / self.rate_per_s


def parse_keys(text: str) -> dict[bytes, Key]:
    """The file's records by digest; ValueError says which record is wrong and why."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"not JSON: {e}") from None
    records = doc.get("keys") if isinstance(doc, dict) else None
    if not isinstance(records, list) or len(records) > MAX_KEYS:
        raise ValueError(f"expected {{\"keys\": [...]}} with at most {MAX_KEYS} records")
    keys: dict[bytes, Key] = {}
    names: set[str] = set()
    for i, r in enumerate(records):
        if not isinstance(r, dict):
            raise ValueError(f"record {i} is not an object")
        unknown = set(r) - {"name", "sha256", "max_in_flight", "rate_per_s", "burst", "metrics"}
        name, digest = r.get("name"), r.get("sha256")
        if unknown:
            raise ValueError(f"record {i}: unknown fields {sorted(unknown)}")
        if not isinstance(name, str) or not KEY_NAME.fullmatch(name) or name in names:
            raise ValueError(f"record {i}: name must be unique, 1-64 of A-Z a-z 0-9 . _ -")
        if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
            raise ValueError(f"record {name}: sha256 must be 64 lower-case hex digits (the key's hash, not the key)")
        inflight, rate, burst = r.get("max_in_flight", 8), r.get("rate_per_s", 20.0), r.get("burst", None)
        burst = 2 * rate if burst is None else burst
        for what, v in (("max_in_flight", inflight), ("rate_per_s", rate), ("burst", burst)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0 or v != v or v == float("inf"):
                raise ValueError(f"record {name}: {what} must be a positive number")
        if burst < 1:
            raise ValueError(f"record {name}: burst must be at least 1")
        if not isinstance(r.get("metrics", False), bool):
            raise ValueError(f"record {name}: metrics must be true or false")
        names.add(name)
        keys[bytes.fromhex(digest)] = Key(name, bytes.fromhex(digest), int(inflight), float(rate), float(burst),
                                          bool(r.get("metrics", False)))
    return keys


def presented_key(headers: dict[str, str]) -> str | None:
    """The key a request carries: ``Authorization: Bearer KEY`` or ``X-API-Key: KEY``."""
    auth = headers.get("authorization", "")
    if auth[:7].lower() == "bearer ":
        return auth[7:].strip() or None
    return headers.get("x-api-key", "").strip() or None


@dataclass(frozen=True)
class Decision:
    """What the guard does with a request: let it in (``key`` set, or keys off), or refuse it."""

    key: Key | None = None
    slug: str | None = None
    detail: str = ""
    headers: dict[str, str] = field(default_factory=dict)


class KeyRing:
    """The keys in force. Enabled only with a file; a file that cannot be read at startup stops
    the service (a typo must not open it to everyone); a bad edit later keeps the keys in force
    and logs why."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._keys: dict[bytes, Key] = {}
        self._stamp: tuple[int, int] | None = None
        self._checked = 0.0
        if path is not None:
            self._load(strict=True)

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def names(self) -> list[str]:
        with self._lock:
            return sorted(k.name for k in self._keys.values())

    def _load(self, strict: bool) -> None:
        assert self.path is not None
        try:
            st = self.path.stat()
            keys = parse_keys(self.path.read_text())
        except (OSError, ValueError) as e:
            if strict:
                raise ValueError(f"API keys file {self.path}: {e}") from None
            log.error("API keys file %s not reloaded, the previous keys stay in force: %s", self.path, e)
            return
        with self._lock:
            # Counters of keys that stay carry over: a reload must not reset anyone's limits.
            for digest, key in keys.items():
                old = self._keys.get(digest)
                if old is not None:
                    key.in_flight, key.tokens, key.refilled = old.in_flight, min(old.tokens, key.burst), old.refilled
            self._keys, self._stamp = keys, (st.st_mtime_ns, st.st_size)
        log.info("API keys loaded: %s", ", ".join(sorted(k.name for k in keys.values())) or "none")

    def reload(self) -> None:
        """Read the file again now (SIGHUP)."""
        if self.path is not None:
            self._load(strict=False)

    def _maybe_reload(self, now: float) -> None:
        if now - self._checked < RELOAD_CHECK_S:
            return
        self._checked = now
        try:
            st = self.path.stat() if self.path else None
        except OSError:
            return
        if st is not None and (st.st_mtime_ns, st.st_size) != self._stamp:
            self._load(strict=False)

    def admit(self, path: str, headers: dict[str, str]) -> Decision:
        """Authenticate and take a slot: 401 without a valid key, 403 for /metrics without the
        metrics right, 429 past the key's in-flight limit or rate. A let-in request with a key
        must be ``release``d."""
        if not self.enabled or path in OPEN_PATHS:
            return Decision()
        now = time.monotonic()
        self._maybe_reload(now)
        given = presented_key(headers)
        if given is None:
            return Decision(slug="unauthorized", detail="this service needs an API key: Authorization: Bearer KEY "
                            "or X-API-Key: KEY", headers={"WWW-Authenticate": 'Bearer realm="dbstereo"'})
        digest = hashlib.sha256(given.encode("utf-8", "surrogateescape")).digest()
        with self._lock:
            found = None
            for known in self._keys:  # every record compared, in constant time: no early exit
                if hmac.compare_digest(known, digest):
                    found = self._keys[known]
            if found is None:
                return Decision(slug="unauthorized", detail="the API key is not valid",
                                headers={"WWW-Authenticate": 'Bearer realm="dbstereo", error="invalid_token"'})
            if path == "/metrics" and not found.metrics:
                return Decision(found, "forbidden", f"key {found.name!r} may not read /metrics")
            if found.in_flight >= found.max_in_flight:
                return Decision(found, "too-many-requests",
                                f"key {found.name!r} has {found.in_flight} requests in flight, its limit",
                                {"Retry-After": "1"})
            wait = found.take(now)
            if wait > 0:
                return Decision(found, "too-many-requests",
                                f"key {found.name!r} is over its rate of {found.rate_per_s:g} requests/s",
                                {"Retry-After": str(max(1, int(wait + 0.999)))})
            found.in_flight += 1
            return Decision(found)

    def release(self, key: Key) -> None:
        with self._lock:
            key.in_flight = max(0, key.in_flight - 1)


def new_key_record(name: str) -> tuple[str, dict]:
    """A fresh random key and its record for the file (only the hash goes in)."""
    if not KEY_NAME.fullmatch(name):
        raise ValueError("a key's name is 1-64 of A-Z a-z 0-9 . _ -")
    key = "dbs_" + secrets.token_urlsafe(32)
    return key, {"name": name, "sha256": hashlib.sha256(key.encode()).hexdigest(), "max_in_flight": 8,
                 "rate_per_s": 20, "burst": 40, "metrics": False}


if __name__ == "__main__":
    import sys

    secret, record = new_key_record(sys.argv[1] if len(sys.argv) > 1 else "client")
    print(f"key (give it to the client; it is not stored): {secret}", file=sys.stderr)
    print(json.dumps(record))
