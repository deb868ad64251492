"""The game's progress on the terminal: one line, as wide as the terminal, updated in place.

On a terminal the line is a ``tqdm`` status line (it is cut to the terminal's width, which it
reads again on every update, so it never wraps); when stderr is a file or a pipe, or ``tqdm`` is
not installed (it comes with the ``sim`` extra), a plain line every ``every_s`` simulated
seconds. :data:`LEGEND` is printed once before the first line.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any, TextIO

LEGEND = (
    "progress: t = simulated time; per robot: its phase (search, pursue, flee, ...)\n"
    "  and d = its true distance to the evader (m); explored = building share mapped"
)


def progress_line(
    t_s: float, phases: Mapping[str, str], dist_m: Mapping[str, float], explored: float | None = None
) -> str:
    """``t=  12.3 s | explored 40% | pursuer/1 search d=4.2m | ...`` (fields as in :data:`LEGEND`)."""
    parts = [f"t={t_s:6.1f} s"] + ([f"explored {explored:.0%}"] if explored is not None else [])
    for rid in sorted(phases):
        d = dist_m.get(rid)
        parts.append(f"{rid} {phases[rid]}" + (f" d={d:.1f}m" if d is not None else ""))
    return " | ".join(parts)


class ProgressPrinter:
    """Shows progress lines on ``out`` (stderr); nothing at all when ``quiet``."""

    def __init__(self, quiet: bool = False, out: TextIO | None = None, every_s: float = 10.0) -> None:
        self.out = out or sys.stderr
        self.quiet = quiet
        self.every_s = every_s
        self._last_s = -1e9
        self._bar: Any = None
        self._started = False
        if not quiet and self.out.isatty():
            try:
                from tqdm import tqdm  # type: ignore[import-untyped]  # no stubs shipped
            except ImportError:  # the plain lines below
                tqdm = None
            if tqdm is not None:
                self._bar = tqdm(file=self.out, bar_format="{desc}", dynamic_ncols=True, leave=True)

    def show(self, t_s: float, line: str) -> None:
        if self.quiet:
            return
        if not self._started:
            self._started = True
            self.out.write(LEGEND + "\n")
        if self._bar is not None:
            self._bar.set_description_str(line, refresh=True)
        elif t_s - self._last_s >= self.every_s:
            self.out.write(line + "\n")
            self.out.flush()
            self._last_s = t_s

    def status(self, status: Mapping[str, Any]) -> None:
        """Show a world status message (``t``, ``phases``, ``dist``, ``explored``)."""
        if status.get("t") is not None:
            t = float(status["t"])
            self.show(t, progress_line(t, status.get("phases", {}), status.get("dist", {}),
                                       status.get("explored")))

    def done(self) -> None:
        """End the line (the summary starts on a fresh one)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
