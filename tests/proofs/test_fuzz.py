"""schemathesis over the whole OpenAPI of a live uvicorn (loopback), once with the client token and once
with the admin token: no 5xx, and every answer conforms (status documented, content type, response
schema, response headers). Upload bodies are real JPEG/PNG bytes, distinct per example, so the fuzzer
reaches the durable store and not only the image check; path parameters are drawn from the fuzzer's
strings and from the real scene and version, so the 200 paths are exercised too."""

from __future__ import annotations

import os
import threading
import time

import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from bench.ingest import SCENE, base_jpeg, distinct
from condo.demo.services import free_port
from server.api.app import create_app
from server.core.config import Settings

CLIENT, ADMIN = "fuzz-client", "fuzz-admin"
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance,
          response_headers_conformance]
UPLOAD = "POST /v1/scenes/{scene}/images"
# per operation and token (the upload 4x): 25 takes about 20 s for both tokens on 2 cores; the README's
# longer run sets CONDO_FUZZ_EXAMPLES
MAX_EXAMPLES = int(os.environ.get("CONDO_FUZZ_EXAMPLES", "25"))

JPEG = base_jpeg(64, 48, seed=1)


def _png(n: int) -> bytes:
    import cv2
    import numpy as np

    image = np.random.default_rng(n).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    return cv2.imencode(".png", image)[1].tobytes()


# real images for the raw upload bodies: distinct bytes per example (a JPEG comment / another PNG)
schemathesis.openapi.media_type("image/jpeg", st.integers(0, 2**31).map(lambda n: distinct(JPEG, n)))
schemathesis.openapi.media_type("image/png", st.integers(0, 2**16).map(_png))


@pytest.fixture(scope="module")
def live_url(scene_data_dir):
    settings = Settings(data_dir=scene_data_dir, client_tokens=CLIENT, admin_token=ADMIN, auto_rounds=False,
                        _env_file=None)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:  # uvicorn exposes no awaitable start from another thread
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10)


@pytest.fixture(scope="module")
def api_schema(live_url):
    schema = schemathesis.openapi.from_url(live_url + "/openapi.json")

    @schema.hook
    def flatmap_path_parameters(context, path_parameters):
        """The fuzzer's own values, or the real scene (and version 1) in their place."""
        if not path_parameters:
            return st.just(path_parameters)
        real = {**path_parameters}
        if "scene" in real:
            real["scene"] = SCENE
        if "version" in real:
            real["version"] = 1
        return st.sampled_from([path_parameters, real])

    @schema.hook
    def map_body(context, body):
        """A multipart upload's `image` part: real JPEG bytes (the fuzzer's binary is not an image)."""
        if isinstance(body, dict) and "image" in body:
            return {**body, "image": distinct(JPEG, hash(repr(body)) & 0x7FFFFFFF)}
        return body

    return schema


FUZZ = settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
                phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))


# schemathesis.pytest.from_fixture breaks on pytest 9 (it reads Function._nodeid), so each operation's
# strategy (valid and invalid data: GenerationMode.POSITIVE and NEGATIVE) is driven with hypothesis here
@pytest.mark.parametrize("token", [CLIENT, ADMIN], ids=["client", "admin"])
def test_fuzz_whole_api(api_schema, token):
    headers = {"Authorization": f"Bearer {token}"}
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert len(operations) >= 13
    sent = []
    for operation in operations:
        cases = st.one_of(*(operation.as_strategy(mode, hooks=api_schema.hooks) for mode in
                            (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)))

        examples = 4 * MAX_EXAMPLES if operation.label == UPLOAD else MAX_EXAMPLES

        @settings(FUZZ, max_examples=examples)
        @given(case=cases)
        def fuzz(case):
            response = case.call_and_validate(headers=headers, checks=CHECKS)
            sent.append((case.operation.label, response.status_code))

        fuzz()
    codes = {}
    for _, code in sent:
        codes[code] = codes.get(code, 0) + 1
    print(f"fuzz ({'client' if token == CLIENT else 'admin'} token): {len(sent)} requests, "
          f"{len(operations)} operations, status codes {dict(sorted(codes.items()))}")
    assert {label for label, _ in sent} == {op.label for op in operations}  # every operation was called
    if token == CLIENT:  # real JPEG/PNG bodies reach the store
        assert sum(1 for label, code in sent if label == UPLOAD and code == 201) >= 5
