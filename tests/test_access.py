"""API keys (service/access.py) through the real app: who may call, what one key's flood gets,
what another key still gets, reloads without a restart, and what never appears (the key itself)."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import time

import httpx
import pytest
from conftest import png_bytes, stereo_pair
from fastapi.testclient import TestClient
from test_service import assert_problem

from service.access import KeyRing, new_key_record, parse_keys
from service.app import create_app

FLEET, OTHER, WATCHER = "dbs_fleet-secret-0123456789", "dbs_other-secret-9876543210", "dbs_watcher-secret-55555"


def _record(name: str, key: str, **limits) -> dict:
    return {"name": name, "sha256": hashlib.sha256(key.encode()).hexdigest(), **limits}


def _write(path, *records) -> None:
    path.write_text(json.dumps({"keys": list(records)}))


@pytest.fixture()
def keyed(tmp_path, settings_factory):
    keys = tmp_path / "keys.json"
    _write(keys, _record("fleet", FLEET, max_in_flight=2, rate_per_s=2, burst=3),
           _record("other", OTHER, max_in_flight=4, rate_per_s=50, burst=50),
           _record("watcher", WATCHER, metrics=True))
    with TestClient(create_app(settings_factory(api_keys_file=keys))) as c:
        yield c, keys


def _pair_files():
    left, right = stereo_pair(64, 96)
    return {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}


def test_without_a_key_or_with_a_wrong_one_it_is_401(keyed):
    c, _ = keyed
    for headers in ({}, {"Authorization": "Bearer dbs_wrong"}, {"X-API-Key": "dbs_wrong"}, {"Authorization": "Basic x"}):
        r = c.post("/v1/disparity", files=_pair_files(), headers=headers)
        body = assert_problem(r, 401, "unauthorized")
        assert r.headers["www-authenticate"].startswith("Bearer") and r.headers["connection"] == "close"
        assert "dbs_wrong" not in r.text and "dbs_wrong" not in json.dumps(body)
    for path in ("/v1/models", "/v1/rigs", "/", "/metrics", "/v2/models/dbstereo-tiny"):
        assert_problem(c.get(path), 401, "unauthorized")


def test_a_valid_key_in_either_header_is_served_and_health_stays_open(keyed):
    c, _ = keyed
    assert c.post("/v1/disparity", files=_pair_files(), headers={"Authorization": f"Bearer {OTHER}"}).status_code == 200
    assert c.post("/v1/disparity", files=_pair_files(), headers={"X-API-Key": OTHER}).status_code == 200
    for path in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"):
        assert c.get(path).status_code == 200, path


def test_metrics_need_a_key_with_the_metrics_right_and_show_names_never_keys(keyed):
    c, _ = keyed
    c.get("/v1/models", headers={"X-API-Key": OTHER})
    assert_problem(c.get("/metrics", headers={"X-API-Key": OTHER}), 403, "forbidden")
    text = c.get("/metrics", headers={"X-API-Key": WATCHER}).text
    assert 'dbstereo_key_requests_total{key="other",status="200"}' in text
    assert 'dbstereo_rejections_total{reason="forbidden"}' in text
    for secret in (FLEET, OTHER, WATCHER):
        assert secret not in text and hashlib.sha256(secret.encode()).hexdigest() not in text


def test_one_keys_flood_gets_429_while_another_key_is_served(keyed):
    """fleet: 2 requests/s with a burst of 3. Its flood is refused with Retry-After; other's
    requests in the same moment are all answered."""
    import time

    c, _ = keyed
    t0 = time.monotonic()
    codes = [c.get("/v1/models", headers={"X-API-Key": FLEET}).status_code for _ in range(8)]
    elapsed = time.monotonic() - t0
    # The burst, then refusals; on a loaded machine the 8 requests take long enough for the
    # bucket to refill a token or two (2 per second), and only those may pass.
    assert codes[:3] == [200, 200, 200] and set(codes[3:]) <= {200, 429} and 429 in codes, codes
    assert codes.count(200) <= 3 + int(2 * elapsed), (codes, elapsed)
    r = c.get("/v1/models", headers={"X-API-Key": FLEET})
    assert_problem(r, 429, "too-many-requests")
    assert int(r.headers["retry-after"]) >= 1 and "fleet" in r.json()["detail"]
    assert all(c.get("/v1/models", headers={"X-API-Key": OTHER}).status_code == 200 for _ in range(8))


def test_in_flight_limit_per_key(tmp_path, settings_factory):
    """fleet may have 2 requests in flight: a third at the same moment is 429, other's are served.
    Through the ASGI app with concurrent requests (each a real inference)."""
    keys = tmp_path / "keys.json"
    _write(keys, _record("fleet", FLEET, max_in_flight=2, rate_per_s=100, burst=100),
           _record("other", OTHER, max_in_flight=8, rate_per_s=100, burst=100))
    app = create_app(settings_factory(api_keys_file=keys))

    async def run() -> tuple[list[int], list[int]]:
        files = _pair_files()
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://t") as client:
                def post(key):
                    return client.post("/v1/disparity", files=files, headers={"X-API-Key": key})
                fleet = await asyncio.gather(*(post(FLEET) for _ in range(5)))
                other = await asyncio.gather(*(post(OTHER) for _ in range(3)))
        return [r.status_code for r in fleet], [r.status_code for r in other]

    fleet, other = asyncio.run(run())
    assert fleet.count(200) >= 2 and 429 in fleet, fleet
    assert other == [200, 200, 200], other


@pytest.mark.slow
def test_keys_are_reloaded_when_the_file_changes_without_a_restart(keyed):
    c, keys = keyed
    assert c.get("/v1/models", headers={"X-API-Key": OTHER}).status_code == 200
    _write(keys, _record("watcher", WATCHER, metrics=True), _record("newcomer", "dbs_newcomer-key-000"))
    os.utime(keys, ns=(time.time_ns() + 10**9, time.time_ns() + 10**9))
    time.sleep(1.1)  # the file is checked at most once a second
    assert_problem(c.get("/v1/models", headers={"X-API-Key": OTHER}), 401, "unauthorized")
    assert c.get("/v1/models", headers={"X-API-Key": "dbs_newcomer-key-000"}).status_code == 200
    keys.write_text("{broken")  # a bad edit keeps the keys in force
    os.utime(keys, ns=(time.time_ns() + 2 * 10**9, time.time_ns() + 2 * 10**9))
    time.sleep(1.1)
    assert c.get("/v1/models", headers={"X-API-Key": "dbs_newcomer-key-000"}).status_code == 200


def test_a_bad_keys_file_stops_the_start(tmp_path, settings_factory):
    bad = tmp_path / "keys.json"
    bad.write_text(json.dumps({"keys": [{"name": "x", "sha256": FLEET}]}))  # the key itself, not its hash
    with pytest.raises(ValueError, match="sha256"):
        create_app(settings_factory(api_keys_file=bad))
    with pytest.raises(ValueError, match="keys file"):
        KeyRing(tmp_path / "missing.json")


@pytest.mark.parametrize("records,fragment", [
    ([{"name": "a b", "sha256": "0" * 64}], "name"),
    ([{"name": "a", "sha256": "0" * 64}, {"name": "a", "sha256": "1" * 64}], "unique"),
    ([{"name": "a", "sha256": "0" * 64, "rate_per_s": 0}], "rate_per_s"),
    ([{"name": "a", "sha256": "0" * 64, "max_in_flight": True}], "max_in_flight"),
    ([{"name": "a", "sha256": "0" * 64, "admin": True}], "unknown fields"),
])
def test_bad_records_are_named(records, fragment):
    with pytest.raises(ValueError, match=fragment):
        parse_keys(json.dumps({"keys": records}))


def test_a_new_record_holds_only_the_hash():
    key, record = new_key_record("robot-7")
    assert key not in json.dumps(record) and record["sha256"] == hashlib.sha256(key.encode()).hexdigest()
    assert len(parse_keys(json.dumps({"keys": [record]}))) == 1


@pytest.mark.slow
def test_sighup_reloads_the_keys_and_logs_carry_names_never_keys(server, tmp_path):
    """Through ``dbstereo serve``: the file is rewritten with the same size and mtime (so only the
    signal can tell), SIGHUP makes the new key valid; the log names keys and never shows one."""
    import signal

    keys = tmp_path / "keys.json"
    _write(keys, _record("first", "dbs_first-key-aaaa", rate_per_s=1, burst=1))
    stamp = keys.stat()
    port, proc = server(DBSTEREO_API_KEYS_FILE=str(keys))
    url = f"http://127.0.0.1:{port}/v1/models"
    assert httpx.get(url, headers={"X-API-Key": "dbs_first-key-aaaa"}).status_code == 200
    assert httpx.get(url, headers={"X-API-Key": "dbs_first-key-aaaa"}).status_code == 429  # burst 1: logged
    _write(keys, _record("secnd", "dbs_secnd-key-bbbb", rate_per_s=1, burst=1))
    assert keys.stat().st_size == stamp.st_size
    os.utime(keys, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    time.sleep(1.5)
    assert httpx.get(url, headers={"X-API-Key": "dbs_secnd-key-bbbb"}).status_code == 401  # not seen yet
    proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 10
    while httpx.get(url, headers={"X-API-Key": "dbs_secnd-key-bbbb"}).status_code != 200:
        assert time.monotonic() < deadline, "SIGHUP did not reload the keys"
        time.sleep(0.2)
    assert httpx.get(f"http://127.0.0.1:{port}/healthz").status_code == 200
    proc.terminate()
    log = proc.communicate(timeout=60)[0]
    assert "key first" in log and "API keys loaded: secnd" in log
    assert "dbs_first-key-aaaa" not in log and "dbs_secnd-key-bbbb" not in log


def test_a_stream_needs_a_key_and_holds_its_in_flight_slot(keyed):
    """/v1/stream is admitted by the key as a request is: refused before the handshake with the
    problem+json, and a session counts against the key's in-flight limit while it is open."""
    from starlette.testclient import WebSocketDenialResponse

    c, _ = keyed
    with pytest.raises(WebSocketDenialResponse) as denied:
        with c.websocket_connect("/v1/stream"):
            pass
    assert denied.value.status_code == 401 and denied.value.json()["type"] == "/problems/unauthorized"
    with c.websocket_connect("/v1/stream", headers={"X-API-Key": FLEET}) as a, \
            c.websocket_connect("/v1/stream", headers={"X-API-Key": FLEET}) as b:
        for ws in (a, b):
            ws.send_text("{}")
            assert ws.receive_json()["type"] == "ready"
        with pytest.raises(WebSocketDenialResponse) as denied:  # fleet's max_in_flight is 2
            with c.websocket_connect("/v1/stream", headers={"X-API-Key": FLEET}):
                pass
        assert denied.value.status_code == 429
    with c.websocket_connect("/v1/stream", headers={"X-API-Key": FLEET}) as ws:  # the slots came back
        ws.send_text("{}")
        assert ws.receive_json()["type"] == "ready"
