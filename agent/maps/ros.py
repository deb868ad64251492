"""ROS ``map_server`` maps: a YAML description plus a PGM image (read and write).

Only the flat YAML subset map files use is parsed (scalars and one inline list), so no
YAML dependency is needed. Pixel rule (trinary, as nav2): grey ``v`` gives occupancy
probability ``p = (255 - v) / 255`` (``p = v / 255`` when ``negate``); ``p > occupied_thresh``
is occupied, ``p < free_thresh`` free, anything else unknown. Image row 0 is the top of the
map, so rows are flipped into the grid's bottom-up orientation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agent.maps.aria import MapFormatError
from agent.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid


def _parse_flat_yaml(path: Path, text: str) -> dict[str, str | list[float]]:
    out: dict[str, str | list[float]] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise MapFormatError(f"{path}:{lineno}: expected 'key: value', got {raw!r}")
        value = value.strip()
        if value.startswith("["):
            try:
                out[key.strip()] = [float(v) for v in value.strip("[]").split(",")]
            except ValueError as e:
                raise MapFormatError(f"{path}:{lineno}: bad list {value!r}") from e
        else:
            out[key.strip()] = value.strip("'\"")
    return out


def read_pgm(path: Path) -> NDArray[np.uint8]:
    """Read a binary (P5) or ASCII (P2) 8-bit PGM image, row 0 at the top."""
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise MapFormatError(f"{path}: cannot read image: {e.strerror}") from e
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(raw) and raw[pos : pos + 1].isspace():
            pos += 1
        if raw[pos : pos + 1] == b"#":
            pos = raw.index(b"\n", pos) + 1
            continue
        start = pos
        while pos < len(raw) and not raw[pos : pos + 1].isspace():
            pos += 1
        if start == pos:
            raise MapFormatError(f"{path}: truncated PGM header")
        tokens.append(raw[start:pos])
    magic, w, h, maxval = tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3])
    if maxval > 255:
        raise MapFormatError(f"{path}: 16-bit PGM not supported")
    if magic == b"P5":
        body = np.frombuffer(raw, dtype=np.uint8, count=w * h, offset=pos + 1)
    elif magic == b"P2":
        body = np.array(raw[pos:].split(), dtype=np.int64)[: w * h].astype(np.uint8)
    else:
        raise MapFormatError(f"{path}: not a PGM image (magic {magic!r})")
    if body.size != w * h:
        raise MapFormatError(f"{path}: image data truncated ({body.size} of {w * h} pixels)")
    img = body.reshape(h, w)
    if maxval != 255:
        img = (img.astype(np.float64) * 255.0 / maxval).round().astype(np.uint8)
    return img


def load_ros_map(yaml_path: str | Path) -> OccupancyGrid:
    """Load a ROS map YAML (and the image it names, relative to the YAML's folder)."""
    yaml_path = Path(yaml_path)
    try:
        meta = _parse_flat_yaml(yaml_path, yaml_path.read_text())
    except OSError as e:
        raise MapFormatError(f"{yaml_path}: cannot read: {e.strerror}") from e
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapFormatError(f"{yaml_path}: missing required key {key!r}")
    image = yaml_path.parent / str(meta["image"])
    img = read_pgm(image) if image.suffix.lower() == ".pgm" else _read_other(image)
    res = float(str(meta["resolution"]))
    origin = meta["origin"]
    if not isinstance(origin, list) or len(origin) < 2:
        raise MapFormatError(f"{yaml_path}: origin must be [x, y, yaw]")
    negate = str(meta.get("negate", "0")).lower() in ("1", "true")
    occ_t = float(str(meta.get("occupied_thresh", "0.65")))
    free_t = float(str(meta.get("free_thresh", "0.196")))
    p = img.astype(np.float64) / 255.0
    if not negate:
        p = 1.0 - p
    data = np.full(img.shape, UNKNOWN, dtype=np.int8)
    data[p > occ_t] = OCCUPIED
    data[p < free_t] = FREE
    return OccupancyGrid(np.ascontiguousarray(data[::-1]), res, origin[0], origin[1], name=yaml_path.name)


def _read_other(image: Path) -> NDArray[np.uint8]:
    import cv2  # only for PNG/BMP map images

    img = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise MapFormatError(f"{image}: cannot read image")
    return np.asarray(img, dtype=np.uint8)


def save_ros_map(grid: OccupancyGrid, yaml_path: str | Path) -> Path:
    """Write ``grid`` as ``<name>.yaml`` + ``<name>.pgm`` (map_saver trinary values 254/0/205).

    free_thresh is written as 0.196 (ROS 1 map_saver), not nav2's 0.25: with 0.25 the
    unknown grey 205 (p = 0.196) would read back as free.
    """
    yaml_path = Path(yaml_path)
    pgm = yaml_path.with_suffix(".pgm")
    img = np.full(grid.shape, 205, dtype=np.uint8)
    img[grid.data == FREE] = 254
    img[grid.data >= 50] = 0
    h, w = img.shape
    header = f"P5\n# CREATOR: pe-agent {grid.resolution_m:.3f} m/pix\n{w} {h}\n255\n".encode()
    pgm.write_bytes(header + np.ascontiguousarray(img[::-1]).tobytes())
    yaml_path.write_text(
        f"image: {pgm.name}\nresolution: {grid.resolution_m:.6f}\n"
        f"origin: [{grid.origin_x_m:.6f}, {grid.origin_y_m:.6f}, 0.000000]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    return yaml_path
