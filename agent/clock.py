"""The robot's clock: the host's monotonic clock, shared by the runner and the drivers.

A robot's runner ticks on it and its drivers stamp readings on it (:mod:`agent.wiring` hands
the one instance to both). It is ``time.monotonic`` itself, seconds since an arbitrary origin
(usually boot), never stepped by NTP: the drivers' keep-alive and deadman timers need that, and
it is also their default time source, so a driver built without a clock still agrees. The
simulations run on the world's clock instead (``sim_agent.run``).
"""

from __future__ import annotations

import time


class MonotonicClock:
    """:class:`agent.ports.Clock` on the host's monotonic clock (s)."""

    def now(self) -> float:
        return time.monotonic()
