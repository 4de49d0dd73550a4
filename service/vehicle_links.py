"""The vehicles' MAVLink links of a running service (service.daemon): one
:class:`~robustloc.bridges.mavlink_link.MavlinkLink` per vehicle, its tlog, and what its
thread hands the worker.

Each link decodes its frames on its own thread, never on Zenoh's; its inbox is bounded in
bytes only: Zenoh's callback never waits, and what it delivered within the bound is never
lost (the link's thread waits for room in the worker's queue instead: ``Inputs.put``). The
vehicle's autopilot heartbeat is noted as heard when it arrived, before it queues, so a
heartbeat behind a burst of bearings still keeps the link alive (``ServiceCore.tick``).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import zenoh

from robustloc.bridges import autopilot
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.signing import SigningConfig
from robustloc.bridges.tlog import CLOSE_TIMEOUT, TlogWriter
from robustloc.errors import ConfigError, RobustlocError
from robustloc.service.config import ServiceConfig
from robustloc.service.worker import CommandOrder, Inputs

log = logging.getLogger("robustloc.service.daemon")   # the service's own lines, as they were


class VehicleLinks:
    """The links (``links``: vehicle -> MavlinkLink), their tlogs under ``tlog_dir``, and
    ``heard`` (vehicle -> monotonic s its autopilot's heartbeat last arrived, written on the
    link's thread); their messages go to ``inputs``, each noted in ``order`` first."""

    def __init__(self, config: ServiceConfig, inputs: Inputs, order: CommandOrder, tlog_dir: Path | None) -> None:
        self.config = config
        self.inputs = inputs
        self.order = order
        self.tlog_dir = tlog_dir
        self.links: dict[int, MavlinkLink] = {}
        self._tlogs: dict[int, TlogWriter] = {}   # vehicle -> its tlog
        #: vehicle -> monotonic s its autopilot's heartbeat last arrived (written by the link's callback)
        self._heard: dict[int, float] = {}

    def open(self, session: zenoh.Session, inbox_bytes: int) -> None:
        """A link per vehicle on ``session``, each inbox ``inbox_bytes`` as counted."""
        signing = None
        if self.config.signing_key:
            signing = SigningConfig(key_file=self.config.signing_key)
        for v in self.config.vehicles:
            # decoded on the link's thread, never on Zenoh's; an inbox bounded in bytes only:
            # Zenoh's callback never waits, and what it delivered within the bound is never
            # lost (the link's thread waits for room in the worker's queue instead: Inputs.put)
            link = MavlinkLink(session, v, side="gcs", prefix=self.config.prefix, source_system=self.config.system_id,
                               source_component=self.config.component_id, signing=signing,
                               recv_queue=False, inbox_size=0, inbox_bytes=inbox_bytes)
            self.links[v] = link
            link.watch_heartbeats(self.config.autopilot_component)   # its heartbeats noted as they arrive
            link.add_callback(lambda msg, v=v: self._on_mavlink(v, msg))
            # another ground station's commands on the same key: the operator takes over
            link.add_peer_callback(lambda msg, v=v: self._on_station(v, msg))
            if self.tlog_dir is not None:
                self._tlogs[v] = self._open_tlog(v)   # its own thread writes the file
                link.add_frame_tap(self._tlogs[v].write)

    def close(self) -> None:
        """Close the links, then the tlogs (all together within CLOSE_TIMEOUT s, however many stall)."""
        for link in self.links.values():
            link.close()
        self.links = {}
        deadline = time.monotonic() + CLOSE_TIMEOUT   # all the tlogs together, however many stall
        for tlog in self._tlogs.values():
            tlog.close(max(0.0, deadline - time.monotonic()))
        self._tlogs = {}

    def _open_tlog(self, vehicle: int) -> TlogWriter:
        try:
            self.tlog_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the tlog directory {self.tlog_dir}: {exc}") from exc
        return TlogWriter(self.tlog_dir / f"vehicle-{vehicle}.tlog")

    def _heartbeats_waiting(self, vehicle: int) -> tuple[float, ...]:
        """The arrivals of ``vehicle``'s autopilot heartbeats still undecoded on its link's
        thread (:meth:`MavlinkLink.undelivered_heartbeats`), () without a link."""
        link = self.links.get(vehicle)
        return () if link is None else link.undelivered_heartbeats()

    def _undelivered_since(self, vehicle: int) -> float | None:
        """The arrival (monotonic s) of the oldest frame of ``vehicle`` its link has not handed on (None: none)."""
        link = self.links.get(vehicle)
        return None if link is None else link.undelivered_since()

    def _on_mavlink(self, vehicle: int, msg: Any) -> None:
        """A message of ``vehicle``'s link, on the link's thread, with its arrival (monotonic
        s, stamped by the link on Zenoh's thread as the sample came): its autopilot's
        heartbeat is noted as heard then, so a heartbeat waiting behind a burst of bearings
        still keeps the link alive (ServiceCore.tick); then it goes to the worker like every
        input, with its stamp (the vehicle's state is judged on when its messages came, not
        on when a worker behind on its input took them)."""
        link = self.links.get(vehicle)
        if link is None:   # a frame its link's thread still delivers after the service's teardown
            self.inputs.dropped += 1
            return
        arrived = link.arrived
        if msg.get_type() == "HEARTBEAT" and autopilot.from_autopilot(msg, vehicle, self.config.autopilot_component) \
                and autopilot.not_rover(msg) is None:   # what the worker takes as its heartbeat (handle_mavlink)
            self._heard[vehicle] = arrived
        # noted before it queues (the worker's queue may be full): a request that came after it waits for it
        self.order.handed_on(vehicle, arrived)
        self.inputs.put(("mavlink", vehicle, msg, link.late, arrived))

    def _on_station(self, vehicle: int, msg: Any) -> None:
        """Another node's message to ``vehicle`` (on the link's thread): only those that drive
        it go to the worker."""
        if autopilot.takeover_by(msg, vehicle) is not None:
            link = self.links.get(vehicle)
            if link is None:
                self.inputs.dropped += 1
                return
            self.order.handed_on(vehicle, link.arrived)
            self.inputs.put(("station", vehicle, msg, link.arrived))

    def counters(self) -> dict[str, int]:
        """Bad frames the MAVLink links dropped (bad CRC, garbage, ...), frames a stalled
        tlog could not keep, for diagnostics."""
        out = {}
        for v, link in list(self.links.items()):
            for name, n in link.stats.items():
                if n and name not in ("received", "sent", "sent_raw"):
                    out[f"link.{v}.{name}"] = n
        for v, tlog in list(self._tlogs.items()):   # frames the tlog's disk could not keep up with
            if tlog.dropped:
                out[f"tlog.{v}.dropped"] = tlog.dropped
            if tlog.failed:
                out[f"tlog.{v}.failed"] = tlog.failed
        return out

    def send_heartbeats(self) -> None:
        """Our HEARTBEAT to every vehicle (MAV_TYPE_ONBOARD_CONTROLLER, autopilot INVALID, ACTIVE)."""
        for link in list(self.links.values()):
            try:
                link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))  # ONBOARD_CONTROLLER, INVALID, ACTIVE
            except RobustlocError as exc:
                log.warning("heartbeat to vehicle %d failed: %s", link.vehicle, exc)
