"""Idempotency across crashes and races: a key whose server died is free within the lease, never a 500."""

from __future__ import annotations

import asyncio
import datetime as dt
import subprocess
import sys
import time

import httpx
import pytest
from api_helpers import ADMIN, CLIENT, client_auth, free_port
from sqlalchemy import event, func, select

from condo.demo.services import REPO, service_env
from server.core.security import principal_id
from server.store.idempotency import reserve_key
from server.store.images import create_keyed_upload
from server.store.tables import IdempotencyKey, Image

URL = "/v1/scenes/lab/images"
LEASE_S = 1.5


@pytest.fixture
def anyio_backend():
    return "asyncio"


def _key(db, key: str) -> IdempotencyKey | None:
    with db.session() as s:
        return s.scalar(select(IdempotencyKey).where(IdempotencyKey.key == key))


def _serve(settings) -> tuple[subprocess.Popen, str]:
    """`condo serve` as its own process over the test's data dir (the lease shortened to LEASE_S)."""
    port = free_port()
    env = service_env(settings.data_dir, f"{CLIENT},client-token-2", ADMIN,
                      {"idempotency_lease_s": LEASE_S, "auto_rounds": "false", "max_upload_bytes": 200_000})
    proc = subprocess.Popen([sys.executable, "-m", "condo.cli", "serve", "--port", str(port), "--log-level",
                             "warning"], cwd=REPO, env=env, stdin=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, f"condo serve exited with {proc.returncode}"
        try:
            httpx.get(url + "/healthz", timeout=1)
            return proc, url
        except httpx.TransportError:
            assert time.monotonic() < deadline, "condo serve did not start"
            time.sleep(0.1)


async def _wait_in_flight(db, key: str) -> IdempotencyKey:
    deadline = time.monotonic() + 20
    while (row := _key(db, key)) is None or row.state != "in_flight":
        assert time.monotonic() < deadline, "the first request never reserved its key"
        await asyncio.sleep(0.02)
    return row


@pytest.mark.anyio
async def test_key_of_a_killed_server_is_taken_over_within_the_lease(db, settings, jpeg):
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "crash-1"}
    never = asyncio.Event()

    async def stalled_body():
        yield jpeg[:100]
        await never.wait()  # the server dies before the rest comes

    first, url = _serve(settings)
    second = None
    try:
        async with httpx.AsyncClient(base_url=url, timeout=30) as http:
            pending = asyncio.create_task(http.post(URL, content=stalled_body(), headers=headers))
            await _wait_in_flight(db, "crash-1")
            first.kill()  # kill -9: no cleanup runs, the key stays in flight in the database
            first.wait(10)
            pending.cancel()  # its body never ends: the client would wait on it forever
            await asyncio.gather(pending, return_exceptions=True)
        killed_at = time.monotonic()
        second, url = _serve(settings)
        async with httpx.AsyncClient(base_url=url, timeout=30) as http:
            statuses = []
            while True:  # the SDK's retry loop, with a short backoff
                r = await http.post(URL, content=jpeg, headers=headers)
                statuses.append(r.status_code)
                if r.status_code != 409:
                    break
                assert time.monotonic() - killed_at < LEASE_S + 10, statuses
                await asyncio.sleep(0.2)
        recovered_s = time.monotonic() - killed_at
    finally:
        for proc in (first, second):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(20)
    assert r.status_code == 201, r.text
    assert set(statuses[:-1]) <= {409}
    assert recovered_s < LEASE_S + 8  # seconds, not idempotency_stale_s (300 s); a restart takes a few
    assert _key(db, "crash-1").state == "done"


@pytest.mark.anyio
async def test_a_live_slow_request_keeps_its_key_past_the_lease(db, settings, jpeg):
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "slow-1"}
    release = asyncio.Event()

    async def slow_body():
        yield jpeg[:100]
        await release.wait()
        yield jpeg[100:]

    proc, url = _serve(settings)
    try:
        async with httpx.AsyncClient(base_url=url, timeout=30) as http:
            first = asyncio.create_task(http.post(URL, content=slow_body(), headers=headers))
            reserved = await _wait_in_flight(db, "slow-1")
            deadline = time.monotonic() + 20
            # the owner's heartbeat moves beat_at past the lease: the key is older than LEASE_S, still held
            while (_key(db, "slow-1").beat_at - reserved.beat_at) < dt.timedelta(seconds=LEASE_S + 0.1):
                assert time.monotonic() < deadline, "the owner never refreshed its key"
                await asyncio.sleep(0.05)
            retry = await http.post(URL, content=jpeg, headers=headers)
            release.set()
            first = await first
    finally:
        proc.terminate()
        proc.wait(20)
    assert retry.status_code == 409 and retry.json()["error"] == "idempotency_in_flight"
    assert first.status_code == 201


@pytest.mark.anyio
async def test_concurrent_requests_with_one_key_never_500(live_server, db, jpeg):
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "race-1"}
    async with httpx.AsyncClient(base_url=live_server, timeout=30) as http:
        answers = await asyncio.gather(*(http.post(URL, content=jpeg, headers=headers) for _ in range(16)))
    statuses = sorted(r.status_code for r in answers)
    assert set(statuses) <= {201, 409}, statuses
    assert 201 in statuses
    assert len({r.json()["id"] for r in answers if r.status_code == 201}) == 1
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Image)) == 1


def test_a_blob_check_failing_after_the_commit_is_503_keeps_the_answer_and_the_same_request_repairs(
        client, db, settings, jpeg, monkeypatch, caplog):
    """The row and the key's answer are committed before `ensure_blob` runs: its failure is a 503 that
    frees no key, and the same request again replays the 201 and writes the bytes back."""
    import server.api.routes.images as route

    route_drop_key = route.drop_key

    def failing(store, rel, data):
        raise OSError(5, "Input/output error")

    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "after-commit"}
    freed = []
    monkeypatch.setattr(route, "ensure_blob", failing)
    monkeypatch.setattr(route, "drop_key", lambda *a, **k: freed.append(a) or route_drop_key(*a, **k))
    r = client.post(URL, content=jpeg, headers=headers)
    assert r.status_code == 503 and r.json()["error"] == "storage_unavailable", r.text
    assert _key(db, "after-commit").state != "in_flight"  # answered in the commit, not freed
    assert "could not free" not in caplog.text
    assert freed == []  # the route did not try to free a key whose answer committed
    monkeypatch.undo()
    with db.session() as s:
        rel = s.scalars(select(Image.blob_path)).one()
    (settings.blob_dir / rel).unlink()  # the bytes a concurrent eviction took
    again = client.post(URL, content=jpeg, headers=headers)
    assert again.status_code == 201, again.text
    assert (settings.blob_dir / rel).read_bytes() == jpeg


# --- a body that came whole: its key is reserved with its row (docs/input.md, "Eighth pass") -----------


def test_a_keyed_upload_whose_body_came_whole_commits_once(client, db, jpeg):
    commits = []
    event.listen(db.engine, "commit", lambda conn: commits.append(1))
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg",
                                                "Idempotency-Key": "whole"})
    assert r.status_code == 201, r.text
    assert len(commits) == 1  # the key's reservation, the image, its job and the answer: one transaction
    key = _key(db, "whole")
    assert (key.state, key.response) == ("done", r.json())


def test_a_whole_body_retry_of_an_answered_request_is_replayed_from_its_unit(client, db, jpeg, monkeypatch):
    import server.api.routes.images as route

    units = []
    monkeypatch.setattr(route, "create_keyed_upload",
                        lambda *a, **k: units.append(1) or create_keyed_upload(*a, **k))
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "again"}
    first = client.post(URL, content=jpeg, headers=headers)
    again = client.post(URL, content=jpeg, headers=headers)
    assert len(units) == 2  # both answered by the one-unit path, the retry by the key's row it found
    assert first.status_code == again.status_code == 201 and again.json() == first.json()
    assert again.json()["duplicate"] is False  # the first answer, not a duplicate of stored bytes
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Image)) == 1


def test_a_whole_body_request_whose_key_is_in_flight_elsewhere_is_409(client, db, settings, jpeg):
    with db.write() as s:
        reserve_key(s, principal=principal_id(CLIENT), key="busy", owner="other-host:1:ab", lease_s=60,
                    stale_s=300)
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg",
                                                "Idempotency-Key": "busy"})
    assert r.status_code == 409 and r.json()["error"] == "idempotency_in_flight"
    assert _key(db, "busy").owner == "other-host:1:ab"
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Image)) == 0
    # the unit found the key after the blob was written: no row references it (gc collects it)
    assert sum(1 for p in settings.blob_dir.rglob("*") if p.is_file()) == 1
