"""Core statements compiled once and run on the DBAPI cursor: the hot path of ingest, without the engine.

An upload's rows (the idempotency reservation, the image, its label job, the stored answer) are written by
one group-commit writer per process (`server.store.group_commit`), and on SQLite the writers of a host take
turns on one write lock: the time a unit spends in Python caps uploads per second for the whole host.
Executing a prebuilt Core statement still costs SQLAlchemy's execution context per call (cache lookup,
parameter construction, default generation, result setup, events): on a slow 2-core VM about 0.25 ms per
statement on top of the ~0.1 ms the statement costs on the driver's cursor (docs/input.md, "Seventh pass").

`DriverStatement` keeps what that context computes per call and does not depend on the call: the SQL text
for the dialect, the order of its parameters, each parameter's bind processor (JSON, datetimes, the
`UTCDateTime` decorator) and the columns whose Python-side defaults it must fill (``default=`` for an
INSERT, ``onupdate=`` for an UPDATE). `execute` then runs it on the session connection's own DBAPI
connection, so it is part of the same transaction and savepoints as every other statement of the session.
DBAPI errors are wrapped as SQLAlchemy's (`sqlalchemy.exc.DBAPIError.instance`), so callers catch
`IntegrityError` or recognise a full disk exactly as for a Core execution.

Only for statements whose column defaults take no execution context (plain values and zero-argument
callables such as ``utcnow``), which is every default of `server.store.tables`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

from sqlalchemy import Executable
from sqlalchemy.engine import Dialect
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session


class Executed(NamedTuple):
    """What one execution gave: its first row (a RETURNING clause or a SELECT; None if none) and the rows
    it changed (the cursor is closed)."""

    row: tuple | None
    rowcount: int


@dataclass(frozen=True)
class DriverStatement:
    """One statement for one dialect: ``execute(session, params) -> Executed``."""

    sql: str
    dialect: Dialect
    names: tuple[str, ...]  # every bind parameter, in the order a positional paramstyle expects
    keys: Mapping[str, str]  # bind name -> the key of the parameter dict the driver expects (named styles)
    processors: Mapping[str, Callable[[Any], Any]]  # bind name -> bind processor (only those that have one)
    defaults: Mapping[str, Callable[[], Any]]  # bind name -> its Python-side default or literal, when not given

    def execute(self, session: Session, params: Mapping[str, Any]):
        values = {}
        for name in self.names:
            value = params[name] if name in params else self.defaults[name]()
            processor = self.processors.get(name)
            values[name] = processor(value) if processor is not None else value
        args = ([values[n] for n in self.names] if self.dialect.positional
                else {self.keys[n]: v for n, v in values.items()})
        cursor = session.connection().connection.cursor()  # the session's DBAPI connection, in its transaction
        try:
            cursor.execute(self.sql, args)
            return Executed(cursor.fetchone() if cursor.description is not None else None, cursor.rowcount)
        except self.dialect.loaded_dbapi.Error as e:
            raise DBAPIError.instance(self.sql, args, e, self.dialect.loaded_dbapi.Error,
                                      dialect=self.dialect) from e
        finally:
            cursor.close()


def prepare(statement: Executable, dialect: Dialect, keys: list[str]) -> DriverStatement:
    """Compile ``statement`` for ``dialect`` with the parameter ``keys`` every call will pass (an INSERT
    lists those columns plus those with a Python-side default; an UPDATE's ``values()`` as compiled)."""
    compiled = statement.compile(dialect=dialect, column_keys=keys)
    binds = {name: bind for bind, name in compiled.bind_names.items()}  # the parameters the SQL renders
    names = tuple(compiled.positiontup) if dialect.positional else tuple(binds)
    defaults: dict[str, Callable[[], Any]] = {}
    for column in (*compiled.insert_prefetch, *compiled.update_prefetch):
        default = column.default if column in compiled.insert_prefetch else column.onupdate
        if default is None or not (default.is_scalar or default.is_callable):
            raise ValueError(f"column {column.key}: a default DriverStatement cannot fill")
        defaults[column.key] = ((lambda v=default.arg: v) if default.is_scalar
                                else (lambda fn=default.arg: fn(None)))  # zero-argument callables, wrapped
    for name in names:  # a literal of the statement (``.values(state=...)``, ``col == 'x'``) is a constant
        bind = binds[name]
        if name not in keys and name not in defaults and not bind.required and bind.callable is None:
            defaults[name] = lambda v=bind.value: v
    missing = [n for n in names if n not in keys and n not in defaults]
    if missing:
        raise ValueError(f"bind parameters {missing} are neither passed nor filled by a default")
    processors = {}
    for name in names:
        processor = binds[name].type.dialect_impl(dialect).bind_processor(dialect)
        if processor is not None:
            processors[name] = processor
    escaped = getattr(compiled, "escaped_bind_names", {}) or {}
    return DriverStatement(sql=compiled.string, dialect=dialect, names=names,
                           keys={n: escaped.get(n, n) for n in names}, processors=processors, defaults=defaults)
