"""Reader for ARIA / MobileSim ``.map`` files (``2D-Map`` and the ``2D-Map-Ex*`` variants).

The format (ARIA's ArMap): millimetres and degrees, a ``Key: values`` header, ``Cairn:``
objects, then ``LINES`` (wall segments ``x1 y1 x2 y2``) and ``DATA`` (scan points ``x y``)
sections. We rasterise walls, scan points, ``Sim.BoxObstacle`` boxes and ``ForbiddenLine``
cairns (as virtual walls: robots must not cross them) into an :class:`OccupancyGrid`.
Cells are free unless occupied; the region outside the building is classified separately by
:func:`agent.maps.regions.reachable_free`.
"""

from __future__ import annotations

import math
import shlex
from pathlib import Path

import numpy as np

from agent.errors import MapFormatError as MapFormatError  # re-exported: readers catch it here
from agent.maps.grid import FREE, OCCUPIED, NamedPose, OccupancyGrid, rasterize_segments
from agent.types import Pose2


def load_aria_map(path: str | Path, resolution_m: float = 0.05, margin_m: float = 0.5) -> OccupancyGrid:
    """Load an ARIA ``.map`` into a grid of ``resolution_m`` cells (margin added around)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="latin-1").splitlines()
    except OSError as e:
        raise MapFormatError(f"{path}: cannot read map: {e.strerror}") from e
    if not lines or not lines[0].strip().startswith("2D-Map"):
        raise MapFormatError(f"{path}:1: not an ARIA map (first line must start with '2D-Map')")

    segs: list[tuple[float, float, float, float]] = []
    points: list[tuple[float, float]] = []
    poses: list[NamedPose] = []
    section = ""
    for lineno, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line:
            continue
        if line in ("LINES", "DATA") or line.endswith(("_LINES", "_DATA")):
            section = "LINES" if line.endswith("LINES") else "DATA"
            continue
        if section and not line[0].isalpha():
            try:
                vals = [float(v) for v in line.split()]
            except ValueError as e:
                raise MapFormatError(f"{path}:{lineno}: bad number in {section}: {line!r}") from e
            if section == "LINES" and len(vals) == 4:
                segs.append((vals[0], vals[1], vals[2], vals[3]))
            elif section == "DATA" and len(vals) == 2:
                points.append((vals[0], vals[1]))
            else:
                raise MapFormatError(f"{path}:{lineno}: expected {section} entry, got {line!r}")
            continue
        section = ""
        if line.startswith("Cairn:"):
            _parse_cairn(path, lineno, line, segs, poses)

    if not segs and not points:
        raise MapFormatError(f"{path}: map has neither LINES nor DATA")
    seg_m = np.asarray(segs, dtype=np.float64).reshape(-1, 4) / 1000.0
    pts_m = np.asarray(points, dtype=np.float64).reshape(-1, 2) / 1000.0
    xs = np.concatenate([seg_m[:, 0], seg_m[:, 2], pts_m[:, 0]])
    ys = np.concatenate([seg_m[:, 1], seg_m[:, 3], pts_m[:, 1]])
    ox, oy = float(xs.min()) - margin_m, float(ys.min()) - margin_m
    w = math.ceil((float(xs.max()) + margin_m - ox) / resolution_m)
    h = math.ceil((float(ys.max()) + margin_m - oy) / resolution_m)
    occ = np.zeros((h, w), dtype=bool)
    rasterize_segments(occ, seg_m, ox, oy, resolution_m)
    if len(pts_m):
        col = np.floor((pts_m[:, 0] - ox) / resolution_m).astype(np.intp)
        row = np.floor((pts_m[:, 1] - oy) / resolution_m).astype(np.intp)
        occ[row, col] = True
    data = np.where(occ, OCCUPIED, FREE).astype(np.int8)
    return OccupancyGrid(data, resolution_m, ox, oy, name=path.name, poses=tuple(poses))


def _parse_cairn(
    path: Path,
    lineno: int,
    line: str,
    segs: list[tuple[float, float, float, float]],
    poses: list[NamedPose],
) -> None:
    try:
        tok = shlex.split(line[len("Cairn:") :], posix=True)
        kind = tok[0]
        x, y, th = float(tok[1]), float(tok[2]), float(tok[3])
    except (ValueError, IndexError) as e:
        raise MapFormatError(f"{path}:{lineno}: bad Cairn line: {line!r}") from e
    extra = tok[7:] if len(tok) > 7 else []
    label = tok[6] if len(tok) > 6 else ""
    if kind in ("ForbiddenLine",) and len(extra) >= 4:
        x1, y1, x2, y2 = (float(v) for v in extra[:4])
        segs.append((x1, y1, x2, y2))
    elif kind == "Sim.BoxObstacle" and len(extra) >= 4:
        x1, y1, x2, y2 = (float(v) for v in extra[:4])
        c, s = math.cos(math.radians(th)), math.sin(math.radians(th))
        corners = [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
        rc = [(x + c * a - s * b, y + s * a + c * b) for a, b in corners]
        for i in range(4):
            (ax, ay), (bx, by) = rc[i], rc[(i + 1) % 4]
            segs.append((ax, ay, bx, by))
    elif kind in ("RobotHome", "Goal", "GoalWithHeading", "Dock"):
        poses.append(NamedPose(kind, label, Pose2(x / 1000.0, y / 1000.0, math.radians(th))))
