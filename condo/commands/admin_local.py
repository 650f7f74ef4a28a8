"""`condo admin gc|verify|signing-key` and `condo db backup`: offline maintenance that reads the data dir itself
(CONDO_DATA_DIR / CONDO_DATABASE_URL), so it works while the server is down.

Exit codes: 0 done, 1 `verify` found mismatches, 2 bad input (no database, a PostgreSQL backup).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from condo.errors import fail, requires
from condo.settings import server_settings


def _open():

    with requires("server"):
        from server.core.db import Database, DatabaseNotAtHead, check_at_head

    settings = server_settings()
    db = Database(settings.db_url)
    try:
        check_at_head(db.engine)
    except DatabaseNotAtHead as e:
        db.dispose()
        fail(str(e))
    return settings, db


def gc() -> None:
    """Delete orphan blobs, expired idempotency keys, finished round work dirs, dead heartbeat rows and
    versions beyond CONDO_KEEP_VERSIONS (never the published or a pinned one)."""
    from server.store import gc as retention

    settings, db = _open()
    try:
        typer.echo(str(retention.collect(db, settings)))
    finally:
        db.dispose()


def verify() -> None:
    """Hash every version's files and every stored blob; exit 1 listing each mismatch."""
    from server.store.integrity import verify_all
    from server.store.objects import blob_store, model_store

    settings, db = _open()
    try:
        with db.session() as s:
            checked, bad = verify_all(s, model_store(settings), blob_store(settings))
    finally:
        db.dispose()
    for mismatch in bad:
        typer.secho(f"mismatch: {mismatch}", fg="red", err=True)
    typer.echo(f"checked {checked} files: {len(bad)} mismatches")
    if bad:
        raise typer.Exit(code=1)


def backup(path: Path = typer.Argument(..., help="the backup file to write (must not exist)")) -> None:
    """A consistent copy of the SQLite database while the server runs (SQLite's online backup API)."""
    import sqlite3

    with requires("server"):
        from server.core.db import sqlite_file

    settings = server_settings()
    url = settings.db_url
    if not url.startswith("sqlite"):
        fail("condo db backup copies SQLite databases only; for PostgreSQL run\n"
             "  pg_dump --format=custom --file=BACKUP.dump \"$CONDO_DATABASE_URL\"\n"
             "(restore with pg_restore --clean --dbname=...), and back up CONDO_DATA_DIR's blobs/ and models/")
    source = sqlite_file(url)
    if source is None or not source.is_file():
        fail(f"no database at {source}")
    if path.exists():
        fail(f"{path} exists; give a new file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    src = sqlite3.connect(source)
    dst = sqlite3.connect(path)
    try:
        with dst:
            src.backup(dst)
    finally:
        src.close()
        dst.close()
    typer.echo(f"backed up {source} to {path} ({path.stat().st_size} bytes); blobs/ and models/ are files: "
               f"copy {settings.data_dir} too")


def signing_key(as_json: bool = typer.Option(False, "--json", help="algorithm, public_key, key_id as JSON")) -> None:
    """Print the public key clients verify models with (Localizer(signing_key=...), --signing-key).

    Reads CONDO_SIGNING_KEY, or <data dir>/signing-key.pem (created, mode 0600, when it does not exist yet).
    """
    from shared import signing

    settings = server_settings()
    try:
        key = signing.load_or_create_private_key(settings.signing_key_path, create=settings.signing_key is None)
    except (signing.SigningKeyError, OSError) as e:
        fail(str(e))
    if as_json:
        typer.echo(json.dumps({"algorithm": signing.ALGORITHM, "public_key": signing.public_key_text(key),
                               "key_id": signing.key_id(key)}))
    else:
        typer.echo(signing.public_key_text(key))
