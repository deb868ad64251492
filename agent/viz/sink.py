"""Where a Rerun recording goes, chosen from the command line, without importing Rerun.

The Rerun SDK takes most of a second to import; a robot or a simulated game with no viewer
attached never loads it (:func:`open_recording` imports :mod:`agent.viz.rerun_viz` only when
a sink is chosen).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import rerun as rr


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


def open_recording(recording_id: str, sink: RerunSink) -> tuple[rr.RecordingStream, str | None] | None:
    """A recording stream attached to ``sink`` and the URL when serving; None (and Rerun not
    imported) when no sink is chosen."""
    if not sink.enabled:
        return None
    from agent.viz.rerun_viz import open_stream

    return open_stream(recording_id, sink)
