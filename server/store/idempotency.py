"""Idempotency keys (draft-ietf-httpapi-idempotency-key-header), scoped per principal (a hash of the token).

A key's life: `reserve_key` before a streamed body is read (state ``in_flight``, owned by this server process) →
`server.store.images.create_upload` stores the answer with the image (state ``done``, replayed to every
retry) or `drop_key` frees it when the request was refused. A body that came whole with the request's
first message has no streaming window for a retry to meet: its key is reserved and answered in the
image's own transaction (`server.store.images.create_keyed_upload`), one commit instead of two
(docs/input.md, "Eighth pass").

**Crashes.** A key records its ``owner`` (`instance_id`: host, pid and a boot nonce) and ``beat_at``,
refreshed by the owner's `server.store.group_commit.GroupWriter` every ``lease_s / 3`` while the
request runs. A request that dies with its process stops the beat, and a retry more than ``lease_s``
after the last beat takes the key over (seconds, not the ``stale_s`` of rows written before owners
existed). A slow but live request (a body that streams for minutes) keeps its key: its owner still beats.
Clocks: ``beat_at`` is the owner's UTC time, compared with the taker's, so hosts sharing a database need
clocks within a fraction of ``lease_s`` (NTP).

**Races.** The reservation is ``INSERT … ON CONFLICT DO NOTHING`` (SQLite and PostgreSQL), so two
requests with one key never raise a unique violation: one inserts, the other reads the winner's row.
"""

from __future__ import annotations

import datetime as dt
import functools
import os
import secrets
import socket
from dataclasses import dataclass

from sqlalchemy import delete, tuple_, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import Session

from server.store.driver_sql import DriverStatement, prepare
from server.store.tables import IdempotencyKey, utcnow

IN_FLIGHT, ANSWERED = "in_flight", "done"  # idempotency key states

_instance: tuple[int, str] | None = None


def instance_id() -> str:
    """This server process: ``host:pid:nonce`` (the nonce tells a restarted process from a reused pid)."""
    global _instance
    if _instance is None or _instance[0] != os.getpid():  # a forked child is another instance
        _instance = (os.getpid(), f"{socket.gethostname()[:40]}:{os.getpid()}:{secrets.token_hex(4)}")
    return _instance[1]


class KeyTakenOver(RuntimeError):
    """The key this request reserved was taken over (its owner looked dead): its answer is not stored."""


@dataclass(frozen=True)
class IdempotentRequest:
    """A reserved key and the fingerprint of the request that reserved it."""

    principal: str
    key: str
    fingerprint: str
    owner: str  # the server instance that reserved it: the answer is stored only while it still owns it


@functools.lru_cache(maxsize=32)
def _reserve_statement(dialect: Dialect) -> DriverStatement:
    """``INSERT … ON CONFLICT DO NOTHING``, compiled once per engine dialect and run on the driver's cursor
    (a reservation per keyed upload, in the group-commit writer: `server.store.driver_sql`)."""
    insert = (postgresql.insert if dialect.name == "postgresql" else sqlite.insert)(IdempotencyKey.__table__)
    return prepare(insert.on_conflict_do_nothing(), dialect,
                   ["principal", "key", "state", "owner", "beat_at", "created_at"])


def _abandoned(row: IdempotencyKey, now: dt.datetime, lease_s: float, stale_s: float) -> bool:
    if row.beat_at is None:  # reserved before keys had owners: only the old timeout applies
        return now - row.created_at > dt.timedelta(seconds=stale_s)
    return now - row.beat_at > dt.timedelta(seconds=lease_s)


def reserve_key(session: Session, principal: str, key: str, owner: str, lease_s: float,
                stale_s: float) -> IdempotencyKey | None:
    """Reserve a key for this request (None), or return the row of its earlier use, detached: in flight
    (the caller answers 409) or answered (the caller replays it). An in-flight key whose owner stopped
    beating ``lease_s`` ago belonged to a request that died: it is taken over (None)."""
    now = utcnow()
    while True:
        inserted = _reserve_statement(session.get_bind().dialect).execute(session, {
            "principal": principal, "key": key, "state": IN_FLIGHT, "owner": owner, "beat_at": now,
            "created_at": now}).rowcount
        if inserted:
            return None
        row = session.get(IdempotencyKey, (principal, key))
        if row is not None:
            break
        # freed between the conflict and the read (another host's `drop_key` under READ COMMITTED): again
    if row.state == IN_FLIGHT and _abandoned(row, now, lease_s, stale_s):
        # conditional on what was read: two retries racing for a stale key (READ COMMITTED) cannot both win
        taken = session.execute(update(IdempotencyKey).where(
            IdempotencyKey.principal == principal, IdempotencyKey.key == key, IdempotencyKey.state == IN_FLIGHT,
            IdempotencyKey.owner.is_not_distinct_from(row.owner),  # NULL-safe equality (IS on SQLite)
            IdempotencyKey.beat_at.is_not_distinct_from(row.beat_at),
        ).values(owner=owner, beat_at=now, created_at=now, fingerprint=None)
            .execution_options(synchronize_session=False)).rowcount
        if taken:
            session.expire(row)
            return None
        # another retry took it first: the row as read (in flight) makes the caller answer 409
    session.expunge(row)
    return row


def heartbeat(session: Session, owner: str, keys: list[tuple[str, str]]) -> int:
    """Refresh the in-flight keys (principal, key) that live requests of this process hold; returns how
    many. Only those: a key a request failed to free must go stale even while others keep beating."""
    if not keys:
        return 0
    return session.execute(update(IdempotencyKey).where(
        IdempotencyKey.owner == owner, IdempotencyKey.state == IN_FLIGHT,
        tuple_(IdempotencyKey.principal, IdempotencyKey.key).in_(keys)).values(beat_at=utcnow())).rowcount


def drop_key(session: Session, principal: str, key: str, owner: str | None = None) -> None:
    """Free a key whose request was refused (an answered key, or one another process took over, is kept)."""
    where = [IdempotencyKey.principal == principal, IdempotencyKey.key == key, IdempotencyKey.state == IN_FLIGHT]
    if owner is not None:
        where.append(IdempotencyKey.owner == owner)
    session.execute(delete(IdempotencyKey).where(*where))
