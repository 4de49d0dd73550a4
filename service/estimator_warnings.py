"""The estimator's warnings to the log, each said at once and then at most so often
(``ServiceCore``'s part: :class:`EstimatorWarnings`): the estimate restarted from its
records because the gate refused most new bearings, and the bearings' global test calling
their told std wrong. Every restart is counted all the same (``estimator.restarts``), and
health's ``bearing_residual`` has the test at every read.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from robustloc.service.core import ServiceCore

#: the core's logger: these lines are the core's, as they were (an operator's filters on them)
log = logging.getLogger("robustloc.service.core")

#: s between two warnings that the estimator restarted from its records because the gate refused
#: most new bearings (a sustained outlier stream restarts it every few bearings): the first at
#: once, the next, with how many came meanwhile, once this has passed (``estimator.restarts``
#: counts every one)
GATE_WARNING_INTERVAL = 60.0
#: s between two warnings that the bearings' residual calls their told std wrong (the global
#: test of graphs.variance, re-read as the bearings grow): the first at once, then at most
#: one a this often while it still does; health's ``bearing_residual`` has it at every read
BEARING_RESIDUAL_WARNING_INTERVAL = 60.0


class EstimatorWarnings:
    """The warnings of ``core``'s estimator (read at each call: a config change replaces it).
    Made once the journal is restored: the gate restarts it replayed are not warned of."""

    def __init__(self, core: "ServiceCore") -> None:
        self.core = core
        #: the estimator's gate restarts already warned of (or replayed), and when the last warning was
        self._gate_said, self._gate_warned = int(getattr(core.est, "restarts", 0)), -math.inf
        self._residual_warned = -math.inf   # when the bearing residual was last warned of

    def say_gate_restarts(self, now: float, force: bool = False) -> None:
        """Warn that the estimator restarted from its records because the gate refused most
        new bearings (its estimate, not the data, was wrong): the first restart at once, then
        at most one line every GATE_WARNING_INTERVAL s (clock ``now``) with how many came
        since the last line (from the update that made them, or the tick once the interval
        has passed; ``force``: now, as the service stops), so a sustained outlier stream
        cannot flood the log. Every restart is counted all the same (``estimator.restarts``
        on diagnostics)."""
        total = int(getattr(self.core.est, "restarts", 0))
        n = total - self._gate_said
        if n <= 0 or (now - self._gate_warned < GATE_WARNING_INTERVAL and not force):
            return
        if self._gate_warned == -math.inf:
            log.warning("the gate refused most new bearings: the estimate restarted from its records "
                        "(estimator.restarts %d; the next such warnings are held back %.0f s and said in one line)",
                        total, GATE_WARNING_INTERVAL)
        else:
            held = f"{n - 1} warning{'s' if n > 2 else ''} held back; " if n > 1 else ""
            log.warning("the gate refused most new bearings: the estimate restarted from its records %d time%s "
                        "since the last such warning %.0f s ago (%sestimator.restarts %d)",
                        n, "s" if n > 1 else "", now - self._gate_warned, held, total)
        self._gate_said, self._gate_warned = total, now

    def say_bearing_residual(self, now: float) -> None:
        """Warn when the estimator's latest global test of the bearings (health's
        ``bearing_residual``) calls them noisier or less noisy than told: at once, then at
        most once every BEARING_RESIDUAL_WARNING_INTERVAL s (clock ``now``) while it still does."""
        vt = getattr(self.core.est, "variance_test", None)
        if vt is None or vt.verdict == "consistent" or now - self._residual_warned < BEARING_RESIDUAL_WARNING_INTERVAL:
            return
        p = vt.p_over if vt.verdict == "noisier than told" else vt.p_under
        if vt.verdict == "less noisy than told":
            effect = "the published covariance is larger than the bearings warrant"
        elif self.core.config.covariance_scale == "residual":
            effect = f"the published covariance is scaled by {vt.covariance_factor:.3g} (covariance_scale residual)"
        else:
            effect = "the published covariance is too small (covariance_scale model)"
        log.warning("the bearings are %s: the variance factor of their %s is %.3g over %d degrees of freedom "
                    "(chi-square p %.2g under the told std), their std about %.2g x the told one; %s: check the "
                    "bearing noise of the scenario and the sensor (docs/science.md)",
                    vt.verdict, vt.statistic, vt.factor, vt.dof, p, math.sqrt(vt.factor), effect)
        self._residual_warned = now
