"""The service's queryables, owned by :class:`~robustloc.service.daemon.Service`: each
handler sees only the gets it may answer; a write under a wildcard key expression, or a
selector parameter the queryable does not read, is refused first, with one error reply
counted by the worker (``rejected.get``) and nothing done."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import zenoh

from robustloc.bridges import keys
from robustloc.errors import InputError, shown

#: the encoding of the JSON the service sends (replies, refusals, its estimate, plan and
#: diagnostics samples), as the vision bridge's bearings and diagnostics carry it
JSON = zenoh.Encoding.APPLICATION_JSON


def reply_json(query: zenoh.Query, key: str, body: bytes) -> None:
    """An ordinary reply to ``query`` under ``key``: ``body``, JSON."""
    query.reply(key, body, encoding=JSON)


def refuse(query: zenoh.Query, why: str) -> None:
    """A Zenoh error reply to ``query``: ``{"ok": false, "error": why}``."""
    query.reply_err(json.dumps({"ok": False, "error": why}).encode(), encoding=JSON)


#: the selector parameters each queryable (by the last part of its key) reads; any other
#: (Zenoh's own, ``_``-prefixed, aside) is refused, not ignored
SELECTOR_PARAMETERS = {"plan": frozenset({"vehicle"})}


class Queryables:
    """The queryables of a service on ``prefix``; ``count(item)`` hands a refusal's count to
    the worker, which owns the counters, without waiting (Inputs.put_nowait)."""

    def __init__(self, prefix: str, count: Callable[[tuple], None]) -> None:
        self.prefix = prefix
        self.count = count
        self._declared: list[Any] = []
        #: every key the service answers gets on, in declaration order (see _refused_wildcard_write)
        self._keys: list[zenoh.KeyExpr] = []

    def declare(self, session: zenoh.Session, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """A queryable on ``key`` whose ``handler(query)`` sees only the gets it may answer:
        a write under a wildcard is refused first (:meth:`_refused_wildcard_write`)."""
        self._keys.append(zenoh.KeyExpr(key))
        reads = SELECTOR_PARAMETERS.get(key.rsplit("/", 1)[-1], frozenset())
        self._declared.append(session.declare_queryable(
            key, lambda q: None if self._refused_wildcard_write(key, q) or self._refused_parameters(key, reads, q)
            else handler(q)))

    def close(self) -> None:
        """Undeclare them all."""
        for q in self._declared:
            try:
                q.undeclare()
            except zenoh.ZError:
                pass
        self._declared, self._keys = [], []

    def _refused_parameters(self, key: str, reads: frozenset, query: zenoh.Query) -> bool:
        """True if ``query``'s selector has a parameter this queryable does not read (Zenoh's
        own, ``_``-prefixed, aside): it is refused with an error reply, counted
        ``rejected.get``, and nothing is done; answering it as a plain read would let
        ``service/mission?command=stop`` look like a stop that was not made."""
        unread = sorted({name for name, _ in query.parameters if not name.startswith("_")} - reads)
        if not unread:
            return False
        takes = f"it reads only {', '.join(sorted(reads))}" if reads else "it reads none"
        why = str(InputError(f"{key}: selector parameter{'s' if len(unread) > 1 else ''} {', '.join(unread)} "
                             f"not read ({takes}); a write goes in the payload: nothing done"))
        refuse(query, why)
        self.count(("refused", "get", why))
        return True

    def _refused_wildcard_write(self, key: str, query: zenoh.Query) -> bool:
        """True if ``query`` is a write (it carries a payload) whose key expression is not
        exactly ``key``: then it is refused here, in every queryable it reached, and none
        acts on it. The first of the service's queryables it reaches (in declaration order)
        replies the one error and counts it (``rejected.get``), the others stay silent, so
        one get is one refusal however many queryables its wildcard covers."""
        payload = query.payload
        if payload is None or not len(payload):   # (its length: a large payload is not copied to tell)
            return False
        asked = query.key_expr
        if str(asked) == key:
            return False
        first = next((k for k in self._keys if k.intersects(asked)), None)
        if first is not None and str(first) == key:
            why = str(InputError(f"a get with a payload is a write and needs one queryable's exact key "
                                 f"(such as {keys.service_queryable(self.prefix, 'mission')}), "
                                 f"not {shown(str(asked))}: nothing done"))
            refuse(query, why)
            self.count(("refused", "get", why))
        query.drop()
        return True
