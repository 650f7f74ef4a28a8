"""Prometheus metrics (prometheus-client): the server's requests and pool sizes, the worker's work.

Every process has its own `CollectorRegistry` (one per app, one per `Worker`), never the library's global
one: two apps or workers in one test process do not collide, and a number is always this process's. We run
one uvicorn process per server, so its ``/metrics`` is the server's; several servers or workers are several
scrape targets that Prometheus sums (`sum by (route) (rate(condo_http_requests_total[5m]))`). Running
uvicorn with ``--workers N`` would need prometheus-client's multiprocess mode, which we do not use.

| metric | type | labels | from |
|---|---|---|---|
| `condo_http_requests_total` | counter | method, route, status | `MetricsMiddleware` |
| `condo_http_request_duration_seconds` | histogram | method, route, status | `MetricsMiddleware` |
| `condo_upload_bytes` | histogram | status | body bytes the upload route received |
| `condo_pool_images` | gauge | scene, status | `PoolCollector`, the database at scrape time |
| `condo_jobs` | gauge | kind, state | `PoolCollector` |
| `condo_database_up` | gauge | | 0 when the scrape-time queries failed |
| `condo_worker_info` | gauge | worker_id | 1; joins a worker's series to its id |
| `condo_worker_labels_total` | counter | scene, result (accepted, rejected, error), reason | a label job |
| `condo_worker_label_duration_seconds` | histogram | scene | the teacher's time per image |
| `condo_worker_round_duration_seconds` | histogram | scene, outcome | published, not_published, failed, lease_lost |
| `condo_worker_round_iterations_total` | counter | scene | iterations trained |
| `condo_worker_published_versions_total` | counter | scene | versions published |
| `condo_worker_lease_losses_total` | counter | kind (label, round) | a job whose lease another worker took |

``route`` is the route template (``/v1/scenes/{scene}/images``), ``unmatched`` for a path no route knows:
label values never come from client text, so a scanner cannot grow the series without bound.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

logger = logging.getLogger(__name__)

HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
UPLOAD_BUCKETS = tuple(float(1 << k) for k in range(12, 25, 2))  # 4 KiB … 16 MiB
LABEL_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
ROUND_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1200.0, 1800.0, 3600.0, 7200.0)


# --- server ----------------------------------------------------------------------------------------

class HttpMetrics:
    """The request metrics of one app, in ``registry``."""

    def __init__(self, registry: CollectorRegistry):
        labels = ["method", "route", "status"]
        self.requests = Counter("condo_http_requests", "HTTP requests answered", labels, registry=registry)
        self.latency = Histogram("condo_http_request_duration_seconds", "time from the request's arrival to "
                                 "the end of its answer", labels, buckets=HTTP_BUCKETS, registry=registry)
        self.upload_bytes = Histogram("condo_upload_bytes", "body bytes received by the upload route",
                                      ["status"], buckets=UPLOAD_BUCKETS, registry=registry)


class RouteTemplates:
    """A request's route template, from ``load()``: (template, methods or None for any) in routing order,
    read once, at the first request (when every route is registered). A wrong method still names its route;
    'unmatched' when none matches. Its own table, compiled with Starlette's `compile_path`: the router's
    internals (FastAPI's included routers) are not a stable interface, and a request refused by the auth
    middleware never reaches the router."""

    def __init__(self, load: Callable[[], Iterable[tuple[str, Iterable[str] | None]]]):
        self._load, self._table = load, None

    def __call__(self, method: str, path: str) -> str:
        if self._table is None:
            from starlette.routing import compile_path

            table = []
            for template, methods in self._load():
                allowed = {m.upper() for m in methods} if methods else None
                if allowed and "GET" in allowed:
                    allowed.add("HEAD")
                table.append((compile_path(template)[0], template, allowed))
            self._table = table
        partial = None
        for regex, template, methods in self._table:
            if regex.match(path):
                if methods is None or method in methods:
                    return template
                partial = partial or template
        return partial or "unmatched"


class MetricsMiddleware:
    """Pure ASGI: count and time every answer by route template and status, outside auth and the body
    limit (their 401 / 413 count too). It never reads the body: it counts the bytes of the messages the
    app itself receives (for the upload route) and looks at the status of the response start."""

    def __init__(self, app, metrics: HttpMetrics, templates: RouteTemplates, upload_route: tuple[str, str]):
        self.app, self.metrics, self.templates, self.upload_route = app, metrics, templates, upload_route
        self._series: dict[tuple[str, str, str], tuple] = {}  # (method, route, status) -> labelled children

    def _children(self, method: str, route: str, code: str) -> tuple:
        """The counter and histogram children of one label set, looked up once (``labels()`` builds and
        locks on every call); as bounded as the series themselves."""
        found = self._series.get((method, route, code))
        if found is None:
            found = self._series[(method, route, code)] = (
                self.metrics.requests.labels(method, route, code), self.metrics.latency.labels(method, route, code),
                self.metrics.upload_bytes.labels(code) if (method, route) == self.upload_route else None)
        return found

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = time.perf_counter()
        route = self.templates(scope["method"], scope["path"])
        status, received = 500, 0  # an exception before any answer is the 500 the server error handler sends

        async def counting_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
            return message

        async def recording_send(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, counting_receive, recording_send)
        finally:
            requests, latency, upload_bytes = self._children(scope["method"], route, str(status))
            requests.inc()
            latency.observe(time.perf_counter() - started)
            if upload_bytes is not None:
                upload_bytes.observe(received)


class PoolCollector(Collector):
    """Pool sizes and job counts read from the database at scrape time (two grouped counts on indexed
    columns): ``read()`` returns {"pool": [(scene, status, n)], "jobs": [(kind, state, n)]}."""

    def __init__(self, read: Callable[[], dict]):
        self.read = read

    def describe(self):
        return []  # registering must not query the database

    def collect(self):
        up = GaugeMetricFamily("condo_database_up", "1 when the scrape-time database queries succeeded")
        try:
            counts = self.read()
        except Exception:
            logger.warning("metrics: the database queries failed", exc_info=True)
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        pool = GaugeMetricFamily("condo_pool_images", "images by scene and status", labels=["scene", "status"])
        for scene, status, n in counts["pool"]:
            pool.add_metric([scene, status], n)
        yield pool
        jobs = GaugeMetricFamily("condo_jobs", "jobs by kind and state", labels=["kind", "state"])
        for kind, state, n in counts["jobs"]:
            jobs.add_metric([kind, state], n)
        yield jobs


# --- worker ----------------------------------------------------------------------------------------

class WorkerMetrics:
    """One worker's metrics, in its own registry; `serve(port)` exposes them over HTTP."""

    def __init__(self, worker_id: str):
        self.registry = r = CollectorRegistry()
        Gauge("condo_worker_info", "1, labelled with the worker's id", ["worker_id"], registry=r).labels(
            worker_id).set(1)
        self.labels = Counter("condo_worker_labels", "label jobs finished, by result and reason code "
                              "(rate() of it is labels per second)", ["scene", "result", "reason"], registry=r)
        self.label_seconds = Histogram("condo_worker_label_duration_seconds", "the teacher's time per image",
                                       ["scene"], buckets=LABEL_BUCKETS, registry=r)
        self.round_seconds = Histogram("condo_worker_round_duration_seconds", "a round job from its claim to "
                                       "its end", ["scene", "outcome"], buckets=ROUND_BUCKETS, registry=r)
        self.iterations = Counter("condo_worker_round_iterations", "training iterations of rounds", ["scene"],
                                  registry=r)
        self.published = Counter("condo_worker_published_versions", "versions this worker published", ["scene"],
                                 registry=r)
        self.lease_losses = Counter("condo_worker_lease_losses", "jobs whose lease another worker took",
                                    ["kind"], registry=r)
        self._server = None

    def label_done(self, scene: str, accepted: bool, reason: str, seconds: float) -> None:
        code = "ok" if accepted else ((reason or "unknown").split(":", 1)[0] or "unknown")
        self.labels.labels(scene, "accepted" if accepted else "rejected", code).inc()
        self.label_seconds.labels(scene).observe(seconds)

    def serve(self, port: int, addr: str = "0.0.0.0") -> int:
        """Serve ``/metrics`` on ``addr:port`` from a daemon thread (port 0: any free one); the port."""
        self._server, _ = start_http_server(port, addr, registry=self.registry)
        return self._server.server_address[1]

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
