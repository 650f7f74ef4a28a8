"""The API's own documentation: explicit operation ids, descriptions, honest responses, offline /docs."""

from __future__ import annotations

import logging
import re
from html.parser import HTMLParser
from typing import Annotated

import pytest
from fastapi import FastAPI, Header

from server.api.deps import ClientAuth
from server.api.upload_request import METADATA_DOC
from shared.schemas import IDEMPOTENCY_HEADER, MAX_METADATA_BYTES, METADATA_HEADER

# the operation id of every route: what generated clients name their methods
OPERATION_IDS = {
    ("post", "/v1/scenes/{scene}/images"): "uploadImage",
    ("get", "/v1/scenes/{scene}/models/latest"): "getLatestModel",
    ("get", "/v1/signing-key"): "getSigningKey",
    ("get", "/v1/scenes/{scene}/models/{version}"): "getModelVersion",
    ("get", "/v1/scenes/{scene}/models/{version}/weights"): "downloadModelWeights",
    ("get", "/v1/scenes/{scene}/models/{version}/onnx"): "downloadModelOnnx",
    ("get", "/v1/admin/dashboard"): "getDashboard",
    ("post", "/v1/admin/rounds"): "queueRound",
    ("post", "/v1/admin/scenes/{scene}/models/{version}/promote"): "promoteVersion",
    ("post", "/v1/admin/jobs/{job_id}/retry"): "retryJob",
    ("get", "/healthz"): "getLiveness",
    ("get", "/readyz"): "getReadiness",
    ("get", "/admin"): "getAdminPage",
    ("post", "/admin/login"): "adminLogin",
    ("post", "/admin/logout"): "adminLogout",
}


def operations(spec: dict):
    for path, item in spec["paths"].items():
        for method, op in item.items():
            yield method, path, op


def test_every_route_has_its_explicit_camel_case_operation_id(client):
    spec = client.get("/openapi.json").json()
    found = {(method, path): op["operationId"] for method, path, op in operations(spec)}
    assert found == OPERATION_IDS
    assert all(re.fullmatch(r"[a-z]+[A-Za-z]*", op_id) for op_id in found.values())


def test_the_upload_route_declares_its_parameters_as_fastapi_would_derive_them(client):
    """The upload route solves no dependency (its hot path): what it declares by hand is what these
    parameters would generate."""
    reference = FastAPI()

    @reference.post("/v1/scenes/{scene}/images")
    async def upload(scene: str, _: ClientAuth,
                     key: Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER, max_length=255)] = None,
                     meta: Annotated[str | None, Header(alias=METADATA_HEADER, max_length=MAX_METADATA_BYTES,
                                                        description=METADATA_DOC)] = None): ...

    expected = reference.openapi()["paths"]["/v1/scenes/{scene}/images"]["post"]
    actual = client.get("/openapi.json").json()["paths"]["/v1/scenes/{scene}/images"]["post"]
    assert actual["parameters"] == expected["parameters"]
    assert actual["security"] == expected["security"] == [{"HTTPBearer": []}]


def test_every_route_has_a_summary_and_a_description(client):
    for method, path, op in operations(client.get("/openapi.json").json()):
        assert op.get("summary") and len(op.get("description", "")) > 30, (method, path)


@pytest.mark.parametrize("path, codes", [("/healthz", {"200"}), ("/readyz", {"200", "503"})])
def test_health_routes_list_only_the_responses_they_can_give(client, path, codes):
    op = client.get("/openapi.json").json()["paths"][path]["get"]
    assert set(op["responses"]) == codes


def test_token_routes_document_401_and_403(client):
    for method, path, op in operations(client.get("/openapi.json").json()):
        if path.startswith("/v1/"):
            assert {"401", "403"} <= set(op["responses"]), (method, path)


class _Assets(HTMLParser):
    def __init__(self):
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.urls += [value for name, value in attrs if name in ("src", "href", "spec-url") and value]


def _referenced(html: str) -> list[str]:
    parser = _Assets()
    parser.feed(html)
    # URLs the page's inline script loads too (Swagger UI's `url: '/openapi.json'`)
    return parser.urls + re.findall(r"""url:\s*['"]([^'"]+)['"]""", html)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_only_local_assets_and_they_are_served(client, page):
    r = client.get(page)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    urls = _referenced(r.text)
    assert len(urls) >= 3, urls  # script, stylesheet or favicon, the OpenAPI document
    assert "/openapi.json" in urls
    for url in urls:
        assert url.startswith("/") and not url.startswith("//"), f"{page} references {url}, not a local asset"
        asset = client.get(url)
        assert asset.status_code == 200 and len(asset.content) > 100, url
    assert "http://" not in r.text and "https://" not in r.text


def test_readyz_writes_no_log_lines(client, caplog):
    with caplog.at_level(logging.DEBUG):
        first, second = client.get("/readyz"), client.get("/readyz")
    assert first.status_code == second.status_code == 200
    server_side = [f"{rec.name}: {rec.getMessage()}" for rec in caplog.records if not rec.name.startswith("httpx")]
    assert server_side == []  # (httpx is the test's own client logging its requests)


def test_migration_check_outside_readyz_still_logs(db, caplog):
    """The filter that quiets /readyz drops nothing else: Alembic's lines still reach the log elsewhere."""
    from server.core.db import check_at_head

    with caplog.at_level(logging.INFO, logger="alembic"):
        check_at_head(db.engine)
    assert any(rec.name == "alembic.runtime.migration" for rec in caplog.records)
