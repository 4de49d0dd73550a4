"""systemd's readiness and watchdog protocol (``sd_notify(3)``), without libsystemd.

Under a unit with ``Type=notify``, systemd passes ``$NOTIFY_SOCKET`` (a datagram socket,
a path or an abstract name starting with ``@``) and, with ``WatchdogSec=``,
``$WATCHDOG_USEC``. :func:`notify` sends one state such as ``"READY=1"``; outside
systemd (no ``$NOTIFY_SOCKET``) it does nothing. :func:`extend_timeout` asks for more time
before ``READY=1`` (systemd 236 and later).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


def notify(state: str, env: Mapping[str, str] | None = None) -> bool:
    """Send ``state`` (e.g. ``"READY=1\\nSTATUS=serving"``) to systemd; True if sent."""
    env = os.environ if env is None else env
    address = env.get("NOTIFY_SOCKET", "")
    if not address:
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.sendto(state.encode(), address)
    except OSError as exc:
        log.warning("sd_notify %r to %s failed: %s", state.split("\n")[0], env.get("NOTIFY_SOCKET"), exc)
        return False
    return True


def extend_timeout(seconds: float, status: str, env: Mapping[str, str] | None = None) -> bool:
    """``EXTEND_TIMEOUT_USEC`` with ``STATUS=status``: the timeout of the phase the unit is in
    (start-up here: ``TimeoutStartSec``) does not end within ``seconds`` of systemd's receipt
    of this message; it only ever lengthens, and lapses unless sent again within ``seconds``.
    The first must arrive before ``TimeoutStartSec`` runs out; true if sent."""
    return notify(f"EXTEND_TIMEOUT_USEC={round(seconds * 1e6)}\nSTATUS={status}", env)


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """Seconds between ``WATCHDOG=1`` pings (half of ``$WATCHDOG_USEC``), or None when
    systemd asked for none (or asked another process: ``$WATCHDOG_PID``)."""
    env = os.environ if env is None else env
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID")
    if usec <= 0 or (pid and pid != str(os.getpid())):
        return None
    return usec / 2e6
