"""SIGTERM / SIGINT as a ``threading.Event`` the command-line tools stop on.

A Python signal handler runs in the main thread between two bytecodes, possibly while that
thread is inside ``Event.wait`` holding the event's condition lock, or inside logging holding
a handler's lock: setting the event (or logging) there can deadlock the process on its own
lock (``robustloc serve`` hung so on a SIGTERM just after its start line). The handler here
only starts a thread that logs and sets the event once the main thread lets go.
"""

from __future__ import annotations

import logging
import signal
import threading
from typing import Any

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_on_signals(stop: threading.Event, note: bool = False) -> dict[int, Any]:
    """Set ``stop`` on SIGINT / SIGTERM (``note``: log the signal at info); the handlers it
    replaced, for :func:`restore_signals`. Outside the main thread nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        return {}

    def on_signal(signum: int, _frame: Any) -> None:
        def stopping() -> None:
            if note:
                log.info("signal %d: stopping", signum)
            stop.set()

        threading.Thread(target=stopping, name=f"signal-{signum}", daemon=True).start()

    return {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}


def restore_signals(previous: dict[int, Any]) -> None:
    """Put back the handlers :func:`stop_on_signals` replaced."""
    for s, handler in previous.items():
        signal.signal(s, handler)
