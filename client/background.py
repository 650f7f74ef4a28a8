"""What the SDK's two background threads (model updater, upload queue) share: how they are stopped."""

from __future__ import annotations

import logging
import threading

logger = logging.getLogger(__name__)


def stop_thread(thread: threading.Thread | None, stop: threading.Event, wake: threading.Event,
                timeout: float, in_flight: str) -> None:
    """Signal the loop to end, wake it from its wait and join it. A thread still blocked on a network call
    after ``timeout`` is left to finish on its own (it is a daemon) rather than hanging the app's shutdown."""
    stop.set()
    wake.set()
    if thread is not None:
        thread.join(timeout)
        if thread.is_alive():
            logger.warning("%s still running after %.0f s (%s in flight)", thread.name, timeout, in_flight)
