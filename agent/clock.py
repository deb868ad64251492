"""The robot's clock: the host's monotonic clock on the team's time origin.

A robot's runner ticks on it, its drivers stamp readings on it (:mod:`agent.wiring` hands the
one instance to both) and its team messages carry its stamps. It advances as ``time.monotonic``
(never stepped by NTP: the drivers' keep-alive and deadman timers need that) but counts from
the Unix epoch, read once when the process starts: ``time.monotonic`` alone counts from each
host's boot, so two robots' stamps would be minutes apart and every teammate's report would
look stale or from the future. With the robots' clocks synchronised at start (NTP or chrony,
as fleets run them; see docs/field-guide.md), the team's stamps agree to that accuracy. The
simulations run on the world's clock instead (``sim_agent.run``).
"""

from __future__ import annotations

import time

_ORIGIN_S = time.time() - time.monotonic()  # the epoch on the monotonic clock, once per process


class MonotonicClock:
    """:class:`agent.ports.Clock`: the host's monotonic clock counted from the Unix epoch (s)."""

    def now(self) -> float:
        return time.monotonic() + _ORIGIN_S
