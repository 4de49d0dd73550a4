"""What the service watches for its health besides the worker, each owned by
:class:`~robustloc.service.daemon.Service` with the state it alone uses, and the line an
operator reads while a vehicle is not heard from (:func:`waiting_line`):

- :class:`OtherServices`: one service per prefix; another one's liveliness token found at
  the start refuses it, one that appears later withholds every command while it stays;
- :class:`LinkTrouble`: what the links' counters say keeps a vehicle apart from the
  service (MAVLink 2 signing, an inbox full at its bound).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import zenoh

from robustloc.bridges import keys
from robustloc.errors import ConfigError, TransportError
from robustloc.service.vehicles import Link

#: the daemon's logger: these parts are the daemon's, and its lines (an operator's filters on them) are as they were
log = logging.getLogger("robustloc.service.daemon")

#: s a liveliness get waits for another service's token on the prefix before the start goes on
RIVAL_PROBE = 3.0
#: s a vehicle's MAVLink signing trouble is named (health, the waiting line) after its frames last showed it
SIGNING_WINDOW = 10.0
#: acked commands (mode, arm, requests) unanswered before a vehicle that signs is said to drop them
SIGNING_UNANSWERED = 2
#: s health stays degraded after a link last refused a frame at its inbox's bound
INBOX_WINDOW = 60.0


class OtherServices:
    """The other services whose liveliness token is on ``prefix`` (none: this one commands)."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        #: Zenoh ids of the other services whose liveliness token is on this prefix
        self._others: set[str] = set()
        self._lock = threading.Lock()
        self._subscriber = None

    def zids(self) -> list[str]:
        """Zenoh ids of the other services whose liveliness token is on this prefix."""
        with self._lock:
            return sorted(self._others)

    def refuse(self, session: zenoh.Session) -> None:
        """ConfigError if another service's liveliness token is on this prefix: one service
        per prefix (two would drive the same vehicles, both as system ``system_id``)."""
        key = keys.liveliness_service(self.prefix)
        try:
            replies = list(session.liveliness().get(f"{key}/**", timeout=RIVAL_PROBE))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot ask Zenoh for the services on {key}: {exc}") from exc
        found = sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})
        if found:
            token = next((k for k in found if k != key), found[0])
            raise ConfigError(f"another robustloc service runs on prefix {self.prefix} (liveliness token "
                              f"{token}): one service per prefix; stop it, or use another --prefix")

    def watch(self, session: zenoh.Session) -> None:
        """Follow the other services' tokens on this prefix (one that appears while this one
        runs: a start race, or a peer link that joins two networks)."""
        own = str(session.zid())
        base = keys.liveliness_service(self.prefix)

        def on_token(sample: zenoh.Sample) -> None:
            zid = str(sample.key_expr)[len(base) + 1:]
            if zid == own or not zid:
                return
            with self._lock:
                before = set(self._others)
                (self._others.add if sample.kind == zenoh.SampleKind.PUT else self._others.discard)(zid)
                changed = self._others != before
            if changed:
                if sample.kind == zenoh.SampleKind.PUT:
                    log.warning("another service on prefix %s (zenoh id %s): no command is sent until it goes",
                                self.prefix, zid)
                else:
                    log.warning("the other service on prefix %s (zenoh id %s) has gone", self.prefix, zid)

        self._subscriber = session.liveliness().declare_subscriber(f"{base}/*", on_token, history=True)

    def close(self) -> None:
        """Stop following the tokens."""
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except zenoh.ZError:
                pass
        self._subscriber = None


class LinkTrouble:
    """What the links' counters say keeps a vehicle apart from the service; ``signs``: the
    service has a signing_key."""

    def __init__(self, signs: bool) -> None:
        self.signs = signs
        #: vehicle -> (its link's signing refusals and signed frames, monotonic s they last grew)
        self._signing_seen: dict[int, tuple[tuple[int, int, int], float]] = {}
        self._signing_lock = threading.Lock()

    @staticmethod
    def inbox(links: dict[int, Any]) -> list[str]:
        """The vehicles whose link refused frames at its inbox's bound (INBOX_BYTES undecoded)
        within INBOX_WINDOW s: their telemetry is being lost at the door."""
        now = time.monotonic()
        return [f"vehicle {v}: {link.stats['inbox_full']} of its frames refused at the door, its link's inbox "
                f"full ({link.inbox_bytes >> 20} MiB undecoded), the last {now - at:.0f} s ago"
                for v, link in list(links.items())
                if (at := link.inbox_full_at) is not None and now - at <= INBOX_WINDOW]

    def signing(self, links: dict[int, Any], vehicles: dict[Any, dict[str, Any]]) -> dict[int, str]:
        """Vehicles MAVLink 2 signing keeps apart from the service, and why, while their frames
        show it (within SIGNING_WINDOW s): frames refused for a signature that does not verify
        (another key) or for none (the vehicle does not sign) while the vehicle is not heard;
        or, the service without ``signing_key``, frames the vehicle signs while none of the
        last commands it acks (mode, arm, requests) the service sent it has been answered (the
        vehicle's own count, ``commands_unanswered``: another vehicle's answers are not its
        own): an autopilot that signs drops unsigned commands, so the vehicle is heard and
        never moves. ``vehicles``: the state snapshot's."""
        now = time.monotonic()
        out: dict[int, str] = {}
        for v, link in list(links.items()):
            stats = link.stats
            signed = 0 if self.signs else link.mav.signing.sig_count
            counts = (stats.get("bad_signature", 0), stats.get("unsigned_rejected", 0), signed)
            with self._signing_lock:
                was, grew = self._signing_seen.get(v, ((0, 0, 0), -math.inf))
                grown = tuple(n > w for n, w in zip(counts, was))
                if any(grown):
                    grew = now
                self._signing_seen[v] = (counts, grew)
            if now - grew > SIGNING_WINDOW:
                continue
            unheard = vehicles.get(v, {}).get("link") in (Link.WAITING, Link.LOST)
            if counts[0] and unheard:
                out[v] = (f"vehicle {v}: {counts[0]} of its frames refused by MAVLink signing (signed with "
                          "another key, or replayed): is signing_key the vehicle's key?")
            elif counts[1] and unheard:
                out[v] = (f"vehicle {v}: {counts[1]} of its frames refused as unsigned: the vehicle does not sign "
                          "(set up signing on it with the service's key, or run the service without signing_key)")
            elif counts[2] and vehicles.get(v, {}).get("commands_unanswered", 0) >= SIGNING_UNANSWERED:
                asked = vehicles[v]["commands_unanswered"]
                out[v] = (f"vehicle {v}: it signs its frames (MAVLink 2 signing), the service has no signing_key "
                          f"and none of its last {asked} commands was acknowledged: an autopilot that signs drops "
                          "unsigned commands; give the service the vehicle's key (signing_key)")
        return out


def waiting_line(waiting: list[int], signing: dict[int, str], vehicles: dict[int, dict], prefix: str,
                 zenoh_where: str, info: Any) -> str:
    """The operator's line while ``waiting`` (vehicles with no live link) are not heard from
    (``Service.waiting_report``): the keys their heartbeat is awaited on, what their frames
    say instead (``vehicles``: service/state's entries), ``signing``'s trouble, where the
    session listens and connects (``zenoh_where``), its peers and routers (``info``)."""
    others = "".join(f" (frames of system {', '.join(map(str, vehicles[v]['other_systems']))} come on vehicle "
                     f"{v}'s key: is its SYSID_THISMAV {v}?)" for v in waiting
                     if vehicles.get(v, {}).get("other_systems"))
    others += "".join(f" (frames of component {', '.join(map(str, vehicles[v]['other_components']))} of system "
                      f"{v} come, none of them its autopilot's)" for v in waiting
                      if vehicles.get(v, {}).get("other_components"))
    others += "".join(f" (component {c} of system {v} heartbeats as an autopilot: autopilot_component = {c} "
                      "if it is the vehicle's)"
                      for v in waiting for c in vehicles.get(v, {}).get("other_autopilots", ()))
    others += "".join(f" (vehicle {v}'s heartbeat says {vehicles[v]['not_rover']}: the service drives ArduPilot "
                      "Rovers only)" for v in waiting if vehicles.get(v, {}).get("not_rover"))
    others += "".join(f" (vehicle {v} lost: its last heartbeat {vehicles[v]['heartbeat_age']:.0f} s ago; "
                      "nothing is sent to it until it is heard again)" for v in waiting
                      if vehicles.get(v, {}).get("link") == Link.LOST
                      and vehicles[v].get("heartbeat_age") is not None)
    others += "".join(f" ({signing[v].removeprefix(f'vehicle {v}: ')})" for v in waiting if v in signing)
    return (f"waiting for the heartbeat of vehicle{'s' if len(waiting) > 1 else ''} "
            f"{', '.join(map(str, waiting))} on {', '.join(keys.mavlink_out(prefix, v) for v in waiting)}{others}; "
            f"zenoh {zenoh_where}; connected to {len(info.peers_zid())} peer(s), "
            f"{len(info.routers_zid())} router(s)")
