"""SIGTERM / SIGINT stop the command-line tools even when they arrive while the main thread
holds the stop event's lock (inside ``Event.wait``), where setting the event from the handler
deadlocked ``robustloc serve``."""

from __future__ import annotations

import subprocess
import sys

CHILD = r"""
import os, signal, sys, threading
from robustloc.signals import restore_signals, stop_on_signals
stop = threading.Event()
previous = stop_on_signals(stop, note=True)
with stop._cond:                       # where Event.wait holds it when a signal comes
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(1000):              # bytecodes: the handler runs here, the lock held
        pass
assert stop.wait(10), "SIGTERM did not set the stop event"
restore_signals(previous)
assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
print("stopped", flush=True)
"""


def test_a_signal_while_the_main_thread_holds_the_stop_events_lock_stops_it():
    done = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "stopped", done.stderr
