"""Bearer auth: 401 without or with an unknown token, 403 with the wrong kind of token."""

from __future__ import annotations

import pytest
from api_helpers import ADMIN, CLIENT

CLIENT_ROUTES = [("POST", "/v1/scenes/lab/images"), ("GET", "/v1/scenes/lab/models/latest"),
                 ("GET", "/v1/scenes/lab/models/1"), ("GET", "/v1/scenes/lab/models/1/weights"),
                 ("GET", "/v1/scenes/lab/models/1/onnx")]
ADMIN_ROUTES = [("GET", "/v1/admin/dashboard"), ("POST", "/v1/admin/rounds"),
                ("POST", "/v1/admin/scenes/lab/models/1/promote")]


@pytest.mark.parametrize("method,path", CLIENT_ROUTES + ADMIN_ROUTES)
def test_missing_or_unknown_token_is_401(client, method, path):
    for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": f"Basic {CLIENT}"}):
        r = client.request(method, path, headers=headers)
        assert r.status_code == 401, (headers, r.text)
        assert r.json()["error"] == "unauthorized" and r.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize("method,path", CLIENT_ROUTES)
def test_admin_token_on_client_route_is_403(client, method, path):
    r = client.request(method, path, headers={"Authorization": f"Bearer {ADMIN}"})
    assert r.status_code == 403 and r.json()["error"] == "forbidden"


@pytest.mark.parametrize("method,path", ADMIN_ROUTES)
def test_client_token_on_admin_route_is_403(client, method, path):
    r = client.request(method, path, headers={"Authorization": f"Bearer {CLIENT}"})
    assert r.status_code == 403 and r.json()["error"] == "forbidden"


def test_health_needs_no_token(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").status_code == 200
