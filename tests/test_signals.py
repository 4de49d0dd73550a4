"""SIGTERM / SIGINT stop the command-line tools even when they arrive while the main thread
holds the stop event's lock (inside ``Event.wait``), where setting the event from the handler
deadlocked ``robustloc serve``, and when the kernel hands them to another thread while the main
thread waits on the event with no timeout (``robustloc sim`` ignored a SIGTERM so)."""

from __future__ import annotations

import subprocess
import sys

import pytest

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


OTHER_THREAD = r"""
import signal, sys, threading, time
from robustloc.signals import restore_signals, stop_on_signals
stop = threading.Event()
previous = stop_on_signals(stop)
main = threading.main_thread()


def blocked():
    # the main thread inside Event.wait, asleep in the kernel (not between two bytecodes)
    with open(f"/proc/self/task/{main.native_id}/stat") as f:
        state = f.read().rsplit(")", 1)[1].split()[0]
    return sys._current_frames()[main.ident].f_code.co_name == "wait" and state == "S"


def take():
    # once the main thread sleeps in the event's wait, the signal is taken by this thread, as
    # the kernel may choose for a process-directed one
    while not blocked():
        time.sleep(0.001)
    signal.pthread_kill(threading.get_ident(), signal.SIG{name})


threading.Thread(target=take).start()
# no timeout, as `robustloc sim` and the bridges wait: a main thread that never wakes hangs here
stop.wait()
restore_signals(previous)
assert signal.getsignal(signal.SIG{name}) is {default}
assert signal.set_wakeup_fd(-1) == -1, "the wakeup fd was not put back"
print("stopped", flush=True)
"""


@pytest.mark.parametrize("name, default", [("TERM", "signal.SIG_DFL"), ("INT", "signal.default_int_handler")])
def test_a_signal_another_thread_takes_while_the_main_thread_waits_without_timeout_stops_it(name, default):
    child = OTHER_THREAD.replace("{name}", name).replace("{default}", default)
    try:
        done = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"SIG{name} taken by another thread did not wake the main thread's wait")
    assert done.returncode == 0 and done.stdout.strip() == "stopped", done.stderr


REUSED_FD = r"""
import logging, os, signal, threading
from robustloc import signals
from robustloc.signals import restore_signals, stop_on_signals
signals.READER_JOIN = 0.2   # (main waited its 5 s here, then closed the reader's end under it)
entered, gate = threading.Event(), threading.Event()


class Stuck(logging.Handler):   # another thread's write to a full stderr holds the reader here
    def emit(self, record):
        entered.set()
        gate.wait(30)


logging.getLogger("robustloc.signals").addHandler(Stuck())
logging.getLogger("robustloc.signals").setLevel(logging.INFO)
stop = threading.Event()
previous = stop_on_signals(stop, note=True)
watch = previous["watch"]
signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)
assert entered.wait(30), "the reader never logged the signal"
restore_signals(previous)   # the reader still inside logging
r, w = os.pipe()            # the lowest free numbers: the reader's end, were it closed
os.write(w, b"not yours")
os.set_blocking(r, False)
gate.set()
watch.thread.join(30)
assert not watch.thread.is_alive(), "the reader did not end"
assert stop.is_set()
try:
    got = os.read(r, 64)
except BlockingIOError:
    got = b""
assert got == b"not yours", "the reader took another file's bytes"
print("stopped", flush=True)
"""


def test_a_reader_restore_left_inside_logging_never_reads_a_file_that_took_its_number():
    done = subprocess.run([sys.executable, "-c", REUSED_FD], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "stopped", done.stderr
