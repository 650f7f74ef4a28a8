"""Request dependencies: settings, database, authentication, scene lookup."""

from __future__ import annotations

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.errors import ApiError
from server.core.config import Settings
from server.core.db import Database
from server.core.security import Role, principal_id, role_of
from server.store.tables import Scene

bearer = HTTPBearer(auto_error=False, description="client token (upload, poll, download) or admin token")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_db(request: Request) -> Database:
    return request.app.state.db


def _authenticate(request: Request, credentials: HTTPAuthorizationCredentials | None, needed: Role) -> str:
    challenge = {"WWW-Authenticate": "Bearer"}
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
        raise ApiError(401, "unauthorized", "missing bearer token: send 'Authorization: Bearer <token>'",
                       challenge)
    settings: Settings = request.app.state.settings
    role = role_of(credentials.credentials, settings.client_tokens, settings.admin_token)
    if role is None:
        raise ApiError(401, "unauthorized", "unknown token", challenge)
    if role != needed:
        raise ApiError(403, "forbidden", f"this route needs a {needed.value} token, not a {role.value} token")
    return principal_id(credentials.credentials)


def require_client(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> str:
    """The calling client's principal id (a hash of its token)."""
    return _authenticate(request, credentials, Role.client)


def require_admin(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> str:
    return _authenticate(request, credentials, Role.admin)


def _load_scene(db: Database, name: str) -> Scene | None:
    with db.session() as s:
        return s.get(Scene, name)


async def existing_scene(scene: str, request: Request) -> Scene:
    row = await run_in_threadpool(_load_scene, request.app.state.db, scene)
    if row is None:
        raise ApiError(404, "unknown_scene", f"no scene {scene!r}; create it with `condo scene init`")
    return row
