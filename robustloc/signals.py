"""SIGTERM / SIGINT as a ``threading.Event`` the command-line tools stop on.

Two ways a stop signal was lost, both seen:

- The kernel gives a process-directed signal to any thread that does not block it, and the
  tools run many (Zenoh's runtime, the transports' readers). Python runs its handler only in
  the main thread, and only when that thread runs bytecode: a main thread blocked in
  ``stop.wait()`` with no timeout never woke when the signal landed elsewhere (``robustloc sim``
  ignored a SIGTERM so, about 1 run in 6 beside two CPU hogs).
- A handler runs between two bytecodes, possibly while the main thread is inside
  ``Event.wait`` holding the event's condition lock, or inside logging holding a handler's
  lock: setting the event (or logging) there can deadlock the process on its own lock
  (``robustloc serve`` hung so on a SIGTERM just after its start line).

So the handler does nothing. The interpreter's C-level handler, which runs in whichever
thread took the signal, writes the signal's number to a wakeup pipe
(:func:`signal.set_wakeup_fd`); a thread of this module reads it, logs it and sets the event.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from typing import Any

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: s restore waits for the reader to end (it may be inside logging, behind another thread's
#: write); past it the reader ends on its own and closes its end then
READER_JOIN = 5.0


def _ignore(_signum: int, _frame: Any) -> None:
    """The Python-level handler: the wakeup pipe's reader does the work."""


class _Watch:
    """The wakeup pipe, its reader thread and what was there before."""

    def __init__(self, stop: threading.Event, note: bool) -> None:
        self.read_fd, self.write_fd = os.pipe()
        os.set_blocking(self.write_fd, False)   # the C handler must never block
        self.stop, self.note = stop, note
        self.previous_fd = signal.set_wakeup_fd(self.write_fd, warn_on_full_buffer=False)
        self.handlers = {s: signal.signal(s, _ignore) for s in STOP_SIGNALS}
        self.thread = threading.Thread(target=self._read, name="stop-signals", daemon=True)
        self.thread.start()

    def _read(self) -> None:
        """Until the write end closes (:meth:`restore`); the read end is this thread's to
        close: closed under it, its number could be another file's by its next read."""
        try:
            while got := os.read(self.read_fd, 64):
                for signum in got:
                    if signum in STOP_SIGNALS:
                        if self.note:
                            log.info("signal %d: stopping", signum)
                        self.stop.set()
        finally:
            os.close(self.read_fd)

    def restore(self) -> None:
        # the handlers last: until then a signal meets the no-op handler (the tool is stopping
        # already) rather than a KeyboardInterrupt in the middle of putting things back
        signal.set_wakeup_fd(self.previous_fd)
        os.close(self.write_fd)   # the reader reads the end of the pipe, closes its end and returns
        self.thread.join(timeout=READER_JOIN)
        for s, handler in self.handlers.items():
            signal.signal(s, handler)


def stop_on_signals(stop: threading.Event, note: bool = False) -> dict[str, Any]:
    """Set ``stop`` on SIGINT / SIGTERM, whichever thread takes it (``note``: log the signal at
    info); what :func:`restore_signals` puts back. Outside the main thread nothing is installed
    (only the main thread may set handlers)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {"watch": _Watch(stop, note)}


def restore_signals(previous: dict[str, Any]) -> None:
    """Put back the handlers and the wakeup fd :func:`stop_on_signals` replaced."""
    watch = previous.get("watch")
    if watch is not None:
        watch.restore()
