"""`Localizer`: the client SDK. localize() in a few ms, models kept fresh and images fed back in the background.

```python
with Localizer("https://condo.example", "office", token=TOKEN, cache_dir="~/.cache/condo") as loc:
    result = loc.localize(frame_bgr)          # numpy BGR (color="rgb" for RGB), JPEG/PNG bytes or a path
    result.position, result.quaternion        # camera centre (m), camera-to-world wxyz (shared.geometry)
    result.version, result.latency_ms
```
`localize()` never touches the network or the disk: it reads the active model once (see client.updater), runs
the shared preprocessing and the model, and — for a sampled fraction of calls — hands the image to the
upload thread. Models come from the on-disk cache at start (so a client works offline) and from a
background poller that verifies (sha256, the server's Ed25519 signature, a warm-up probe) and hot-swaps
newer versions. A client that talks to a server needs `signing_key=` (or opts in to
`trust_on_first_use=True`, or opts out with `verify=False`): see client.trust.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from client.cache import ModelCache, check_scene_name, verify_files
from client.images import ImageInput, load_image, to_jpeg
from client.probe import check_finite
from client.trust import ModelTrust
from client.updater import ActiveModel, ModelSlot, Updater, load_active
from client.uploader import Uploader, UploadQueue
from client.uploader import default_conf as uploader_defaults
from shared.preprocess import preprocess_blob

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "upload_sample_rate": 0.1,  # fraction of localize() images queued for upload when upload=True
    "client_id": None,  # sent in each upload's metadata
    "http_timeout_s": 30.0,  # per request (a model download streams in chunks under it)
    "close_flush_timeout_s": 5.0,  # close() tries this long to deliver the queue; the rest stays on disk
    "runtime": {},  # client.runtime.default_conf overrides (backend, threads)
    "updater": {},  # client.updater.default_conf overrides
    "uploader": {},  # client.uploader.default_conf overrides (queue bounds, backoff)
    "cache": {},  # client.cache.default_conf overrides
    "probe": {},  # client.probe.default_conf overrides (the warm-up sanity check of every new model)
}


class ModelUnavailable(RuntimeError):
    """No verified model yet: the cache is empty and the server has not delivered one."""


@dataclass(frozen=True)
class LocalizeResult:
    position: np.ndarray  # [3] camera centre in world, metres
    quaternion: np.ndarray  # [4] unit wxyz, camera-to-world rotation, w >= 0
    version: int  # model version that produced it
    latency_ms: float  # the whole localize() call, decoding and preprocessing included
    backend: str  # "onnx" or "torch"

    @property
    def pose(self):
        """As a shared.geometry.Pose."""
        from shared.geometry import Pose

        return Pose(self.position, self.quaternion)

    def to_dict(self) -> dict[str, Any]:
        return {"position": self.position.tolist(), "quaternion_wxyz": self.quaternion.tolist(),
                "version": self.version, "latency_ms": round(self.latency_ms, 3), "backend": self.backend}


class Localizer:
    """A scene's localizer; thread-safe `localize()`. Use as a context manager or call `close()`.

    ``server_url=None`` runs from the cache only (no polling, no uploads).
    ``signing_key``: the server's public key (base64 or PEM text, or a Path; `condo admin signing-key`
    prints it); ``trust_on_first_use=True`` pins the first key the server serves instead; ``verify=False``
    accepts unsigned models. A Localizer with a server_url and none of the three raises ValueError.
    """

    def __init__(self, server_url: str | None, scene: str, token: str | None = None,
                 cache_dir: str | Path | None = "~/.cache/condo", poll_interval_s: float | None = None,
                 upload: bool = True, conf: dict[str, Any] | None = None,
                 on_update: Callable[[ActiveModel], None] | None = None, *,
                 signing_key: str | bytes | Path | None = None, trust_on_first_use: bool = False,
                 verify: bool = True):
        self.conf = {**default_conf, **(conf or {})}
        if not 0.0 <= float(self.conf["upload_sample_rate"]) <= 1.0:
            raise ValueError("upload_sample_rate must be within [0, 1]")
        self.scene = check_scene_name(scene)
        self.server_url = server_url
        self._slot = ModelSlot()
        self._closed = False
        self._upload_credit = 0.0
        self._clients: list[httpx.Client] = []
        self.cache: ModelCache | None = None
        self.updater: Updater | None = None
        self.uploader: Uploader | None = None
        self.queue: UploadQueue | None = None
        if server_url is not None and cache_dir is None:
            raise ValueError("a Localizer that talks to a server needs a cache_dir")
        if cache_dir is not None:
            cache_dir = Path(cache_dir).expanduser()
        make_trust = ModelTrust.for_server if server_url is not None else ModelTrust
        self.trust = make_trust(signing_key, trust_on_first_use, verify, cache_dir)
        try:
            if cache_dir is not None:
                self.cache = ModelCache(cache_dir, scene, self.conf["cache"])
                self._load_from_cache()
            if server_url is not None:
                updater_conf = dict(self.conf["updater"])
                if poll_interval_s is not None:
                    updater_conf["poll_interval_s"] = float(poll_interval_s)
                self.updater = Updater(self._http(server_url, token), scene, self.cache, self._slot, self.trust,
                                       self.conf["runtime"], updater_conf, on_update, self.conf["probe"])
                if upload:
                    uploader_conf = {**uploader_defaults, **self.conf["uploader"]}
                    self.queue = UploadQueue(cache_dir / "uploads" / f"{scene}.sqlite3",
                                             uploader_conf["max_items"], uploader_conf["max_bytes"])
                    self.uploader = Uploader(self._http(server_url, token), scene, self.queue, uploader_conf)
                    self.uploader.start()
                self.updater.start()
        except BaseException:
            self.close(flush_timeout_s=0)
            raise

    @classmethod
    def from_checkpoint(cls, ckpt_dir: str | Path, scene: str | None = None,
                        conf: dict[str, Any] | None = None) -> Localizer:
        """An offline localizer over a checkpoint directory (benchmarks, tests, air-gapped devices)."""
        from shared.checkpoint import read_manifest

        manifest = read_manifest(Path(ckpt_dir))
        head = scene or manifest["scenes"][0]
        loc = cls(None, head if scene else "local", cache_dir=None, upload=False, conf=conf)
        verify_files(Path(ckpt_dir), manifest["files"])
        info = {"scene": head, "version": int(manifest.get("version", 0)), "sha256": manifest["weights_sha256"],
                "files": manifest["files"], "manifest": manifest}
        loc._slot.swap(load_active(Path(ckpt_dir), info, head, loc.conf["runtime"], loc.conf["probe"]))
        return loc

    def _http(self, server_url: str, token: str | None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        client = httpx.Client(base_url=server_url, headers=headers, timeout=float(self.conf["http_timeout_s"]))
        self._clients.append(client)
        return client

    def _load_from_cache(self) -> None:
        found = self.cache.newest_verified(check=lambda info: self.trust.check_cached(self.scene, info))
        if found is None:
            return
        directory, info = found
        try:
            self._slot.swap(load_active(directory, info, self.scene, self.conf["runtime"], self.conf["probe"]))
        except Exception as e:  # a cached model this runtime cannot load: the server will send another
            logger.error("cached model v%s does not load: %s", info.get("version"), e)

    # -- state -----------------------------------------------------------------------------------------
    @property
    def version(self) -> int | None:
        active = self._slot.get()
        return active.version if active else None

    @property
    def backend(self) -> str | None:
        active = self._slot.get()
        return active.runtime.backend if active else None

    def wait_until_ready(self, timeout: float) -> bool:
        """Block until a model is serving (from the cache or the server); False after `timeout` s."""
        return self._slot.ready.wait(timeout)

    def check_for_update(self) -> bool:
        """One synchronous `latest` check (the background thread does this every poll interval)."""
        if self.updater is None:
            return False
        return self.updater.check_once()

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"scene": self.scene, "version": self.version, "backend": self.backend}
        if self.updater is not None:
            out["updater"] = dict(self.updater.stats)
        if self.queue is not None:
            out["upload_queue"] = {"length": len(self.queue), **self.queue.counters()}
        return out

    # -- the hot path ----------------------------------------------------------------------------------
    def localize(self, image: ImageInput, color: str = "bgr", metadata: dict[str, Any] | None = None,
                 upload: bool | None = None) -> LocalizeResult:
        """Pose of one image. `upload` forces (True) or skips (False) queuing it; None samples."""
        start = time.perf_counter()
        active = self._slot.get()  # one read: this call uses this model to the end
        if active is None:
            raise ModelUnavailable(f"no model for scene {self.scene!r} yet: the cache is empty and the "
                                   f"server has not delivered one (wait_until_ready() waits for it)")
        image_bgr, encoded = load_image(image, color)
        t, q = active.runtime.run(preprocess_blob(image_bgr, active.preprocess_conf))
        check_finite(t, q, active.version)  # never an inf or NaN pose: a clear error instead
        result = LocalizeResult(t[0].astype(np.float64), q[0].astype(np.float64), active.version,
                                (time.perf_counter() - start) * 1e3, active.runtime.backend)
        if self.uploader is not None and self._sampled(upload):
            self.uploader.submit(None if encoded is not None else np.ascontiguousarray(image_bgr), encoded,
                                 self._metadata(metadata, result))
        return result

    def _sampled(self, upload: bool | None) -> bool:
        if upload is not None:
            return upload
        self._upload_credit += float(self.conf["upload_sample_rate"])
        if self._upload_credit >= 1.0:
            self._upload_credit -= 1.0
            return True
        return False

    def _metadata(self, metadata: dict[str, Any] | None, result: LocalizeResult | None) -> dict[str, Any]:
        # to the millisecond: the server's track check orders a client's uploads by it
        out: dict[str, Any] = {"captured_at": dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")}
        if self.conf["client_id"]:
            out["client_id"] = self.conf["client_id"]
        if result is not None:
            out["predicted_pose"] = {"t": result.position.tolist(), "q": result.quaternion.tolist()}
            out["predicted_version"] = result.version
        return {**out, **(metadata or {})}

    # -- uploads ---------------------------------------------------------------------------------------
    def upload(self, image: ImageInput, metadata: dict[str, Any] | None = None, color: str = "bgr") -> str:
        """Queue an image on disk (durable when this returns); returns its Idempotency-Key."""
        if self.uploader is None:
            raise RuntimeError("uploads are off for this Localizer (no server_url, or upload=False)")
        image_bgr, encoded = load_image(image, color)
        body = to_jpeg(image_bgr, encoded, self.uploader.conf["jpeg_quality"])
        return self.uploader.put(body, self._metadata(metadata, None))

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every queued upload is delivered; False when `timeout` passed first."""
        return self.uploader.flush(timeout) if self.uploader is not None else True

    # -- lifecycle -------------------------------------------------------------------------------------
    def close(self, flush_timeout_s: float | None = None) -> None:
        """Stop the background threads; undelivered uploads stay queued on disk for the next start."""
        if self._closed:
            return
        self._closed = True
        timeout = self.conf["close_flush_timeout_s"] if flush_timeout_s is None else flush_timeout_s
        if self.updater is not None:
            self.updater.stop()
        if self.uploader is not None:
            if timeout > 0:
                self.uploader.flush(timeout)
            self.uploader.stop()
        if self.queue is not None:
            self.queue.close()
        for client in self._clients:
            client.close()

    def __enter__(self) -> Localizer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten close() must not leave threads polling
        if not getattr(self, "_closed", True) and threading is not None:
            try:
                self.close(flush_timeout_s=0)
            except Exception:
                pass
