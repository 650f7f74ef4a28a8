"""Request dependencies, as ``Annotated`` aliases (the FastAPI full-stack template's `api/deps.py`).

| alias | a route parameter of this type gets | fails with |
|---|---|---|
| `SettingsDep` | the app's `Settings` | |
| `DatabaseDep` | the app's `Database` (open `db.session()` / `db.write()` per unit of work) | |
| `ClientAuth` | the calling client's principal id (a hash of its token) | 401, 403 |
| `AdminAuth` | the admin's principal id | 401, 403 |
| `SceneDep` | the `Scene` row named by the ``{scene}`` path parameter | 404 |

The dependencies that only read app state or compare tokens are ``async`` (no thread hop); the scene
lookup runs its query in the thread pool.

Auth runs before parsing: FastAPI reads and parses a route's body *before* it solves any dependency, so
a dependency alone cannot refuse a tokenless 6 MB JSON body cheaply. `AuthMiddleware` (pure ASGI,
installed by `create_app`) checks the bearer token of every ``/v1/...`` request from its headers alone
(``/v1/admin/...`` needs the admin token, the rest a client token) and answers 401/403 without reading a
byte of the body. It leaves its answer (role, principal) in the request's scope state, where the
`ClientAuth`/`AdminAuth` dependencies take it (they still declare the bearer scheme in the OpenAPI, and
run `authenticate` themselves only for a request the middleware did not see).
There is no request-scoped session: a write transaction holds SQLite's lock and must not span the
reading of a body, so routes open one per unit of work (docs/api.md).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.errors import ApiError, error_bytes
from server.core.config import Settings
from server.core.db import Database
from server.core.security import Role, principal_id, role_of
from server.store.tables import Scene
from shared.schemas import API_PREFIX

bearer = HTTPBearer(auto_error=False, description="client token (upload, poll, download) or admin token")


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_db(request: Request) -> Database:
    return request.app.state.db


SettingsDep = Annotated[Settings, Depends(get_settings)]
DatabaseDep = Annotated[Database, Depends(get_db)]
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


CHALLENGE = {"WWW-Authenticate": "Bearer"}
AUTHENTICATED = "condo_auth"  # scope["state"] key: (Role, principal id) that `AuthMiddleware` found


def authenticate(settings: Settings, scheme: str | None, token: str | None, needed: Role) -> str:
    """The principal id of a bearer token that has the ``needed`` role; ApiError 401 / 403 otherwise.

    Every configured token is compared with `hmac.compare_digest` (`server.core.security.role_of`)."""
    if scheme is None or scheme.lower() != "bearer" or not token:
        raise ApiError(401, "unauthorized", "missing bearer token: send 'Authorization: Bearer <token>'",
                       CHALLENGE)
    role = role_of(token, settings.client_tokens, settings.admin_token)
    if role is None:
        raise ApiError(401, "unauthorized", "unknown token", CHALLENGE)
    if role != needed:
        raise ApiError(403, "forbidden", f"this route needs a {needed.value} token, not a {role.value} token")
    return principal_id(token)


def required_role(path: str) -> Role | None:
    """The role a path needs: admin under /v1/admin, client elsewhere under /v1, none outside /v1."""
    if path == f"{API_PREFIX}/admin" or path.startswith(f"{API_PREFIX}/admin/"):
        return Role.admin
    if path.startswith(f"{API_PREFIX}/"):
        return Role.client
    return None


def parse_authorization(value: str | None) -> tuple[str | None, str | None]:
    """``"Bearer abc"`` -> ("Bearer", "abc"); a missing or one-word header -> (None, None)."""
    scheme, _, token = (value or "").strip().partition(" ")
    return (scheme, token.strip()) if scheme and token.strip() else (None, None)


class AuthMiddleware:
    """Pure ASGI: refuse a ``/v1`` request without the right bearer token before its body is read."""

    def __init__(self, app, settings: Settings):
        self.app, self.settings = app, settings

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and (needed := required_role(scope["path"])) is not None:
            header = next((v for k, v in scope["headers"] if k == b"authorization"), None)
            scheme, token = parse_authorization(header.decode("latin-1") if header is not None else None)
            try:
                principal = authenticate(self.settings, scheme, token, needed)
            except ApiError as e:
                body = error_bytes(e.error, e.detail)
                headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                           (b"connection", b"close")]  # the unread body must not be parsed as a next request
                headers += [(k.lower().encode(), v.encode()) for k, v in (e.headers or {}).items()]
                await send({"type": "http.response.start", "status": e.status, "headers": headers})
                await send({"type": "http.response.body", "body": body})
                return
            scope.setdefault("state", {})[AUTHENTICATED] = (needed, principal)
        await self.app(scope, receive, send)


def principal_of(request: Request, needed: Role) -> str:
    """The middleware's answer for this request when it checked the same role (it always does under
    ``/v1``), else `authenticate` on its Authorization header. The upload route calls it directly (it
    solves no dependency); the aliases below declare the bearer scheme in the OpenAPI."""
    found = request.scope.get("state", {}).get(AUTHENTICATED)
    if found is not None and found[0] is needed:
        return found[1]
    scheme, token = parse_authorization(request.headers.get("authorization"))
    return authenticate(request.app.state.settings, scheme, token, needed)


async def require_client(request: Request, _: Credentials) -> str:
    return principal_of(request, Role.client)


async def require_admin(request: Request, _: Credentials) -> str:
    return principal_of(request, Role.admin)


ClientAuth = Annotated[str, Depends(require_client)]
AdminAuth = Annotated[str, Depends(require_admin)]


def _load_scene(db: Database, name: str) -> Scene | None:
    with db.session() as s:
        return s.get(Scene, name)


async def existing_scene(scene: str, db: DatabaseDep) -> Scene:
    row = await run_in_threadpool(_load_scene, db, scene)
    if row is None:
        raise ApiError(404, "unknown_scene", f"no scene {scene!r}; create it with `condo scene init`")
    return row


SceneDep = Annotated[Scene, Depends(existing_scene)]

# Row numbers in a path: a number past SQLite's INTEGER (and PostgreSQL's BIGINT) names no row, and
# SQLite cannot even bind it (OverflowError, a 500): 422 instead, from the declared bound.
MAX_ROW_NUMBER = 2**63 - 1
VersionPath = Annotated[int, Path(ge=1, le=MAX_ROW_NUMBER, description="version number")]
JobIdPath = Annotated[int, Path(ge=1, le=MAX_ROW_NUMBER, description="job id")]
