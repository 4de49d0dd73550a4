"""The state machines' states, one enum each: a vehicle's link, its step, who drives it, the mission."""

from __future__ import annotations

import enum


class Link(enum.StrEnum):
    """A vehicle's MAVLink link, as the service sees it."""

    WAITING = "waiting"
    CONFIGURING = "configuring"
    READY = "ready"
    CONNECTED = "connected"   # heard, the mission completed: nothing sets it up again
    LOST = "lost"
    REBOOTED = "rebooted"


class Phase(enum.StrEnum):
    """Where a vehicle is in its current step."""

    IDLE = "idle"
    MOVING = "moving"
    AWAITING_BEARING = "awaiting-bearing"
    COMPLETING = "completing"
    DONE = "done"
    OUT = "out"
    NO_BEARINGS = "no-bearings"   # held: it moved max_moves_without_bearing times without a new bearing


class Control(enum.StrEnum):
    """Who drives a vehicle: the service, or a human at a ground station (who always wins)."""

    SERVICE = "service"
    OPERATOR = "paused-by-operator"


class Mission(enum.StrEnum):
    """The mission's state (journaled on every transition)."""

    IDLE = "idle"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPED = "stopped"
    COMPLETED = "completed"
