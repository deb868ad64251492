"""Where a Rerun recording goes, chosen from the command line, without importing Rerun.

The Rerun SDK takes most of a second to import; a robot or a simulated game with no viewer
attached never loads it (:func:`open_recording` imports :mod:`agent.viz.rerun_viz` only when
a sink is chosen).
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from agent.types import RobotId

if TYPE_CHECKING:
    import rerun as rr


DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"


def viewer_executable() -> str | None:
    """The ``rerun`` program (viewer and ``rerun rrd`` tools) of the environment this program
    runs in: the ``bin`` beside ``sys.executable``, whether or not that venv is activated, else
    the one on PATH; None when there is none."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which("rerun")


@dataclass(frozen=True, slots=True)
class RerunSink:
    """Where a recording goes (one of them; None everywhere = no recording)."""

    spawn: bool = False
    connect_url: str | None = None
    save_path: Path | None = None
    serve: bool = False

    @property
    def enabled(self) -> bool:
        return self.spawn or self.connect_url is not None or self.save_path is not None or self.serve


def open_recording(
    recording_id: str,
    sink: RerunSink,
    team: Sequence[RobotId] = (),
    cameras: bool = False,
    layout: bool = True,
) -> tuple[rr.RecordingStream, str | None] | None:
    """A recording stream attached to ``sink`` with the default layout for ``team`` (its
    camera panes when ``cameras``; no layout sent when ``layout`` is False, e.g. by a process
    that is one part of a recording another part lays out) and the URL when serving; None when
    no sink is chosen (and Rerun is not imported) or the viewer cannot be reached (one warning)."""
    if not sink.enabled:
        return None
    from agent.viz.blueprint import blueprint
    from agent.viz.rerun_viz import open_stream

    return open_stream(recording_id, sink, blueprint(team, cameras) if layout else None)
