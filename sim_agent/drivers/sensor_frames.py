"""The simulation-only wire format between the world process and a robot's simulated drivers.

World -> robot, every 100 ms: a msgpack map with odometry (and ground truth), the robot's
start pose, a laser scan and the camera's output on the cycles they are produced (the oracle
detector's detection set, or a rendered image as lossless PNG), and the URLs
of the hardware emulators serving this robot (``ports``: ``base``, ``laser``) when the game
runs the real drivers.
Robot -> world: velocity commands and camera pan. Versioned and validated like team messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import msgpack
import numpy as np

from agent.types import (
    CameraFrame,
    CameraModel,
    Detection,
    DetectionSet,
    LaserScan,
    Odometry,
    Pose2,
    readonly,
)

FRAME_VERSION = 2  # 2: camera images (PNG) besides detection sets


class FrameError(ValueError):
    """A malformed simulation frame."""


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """What one robot's sensors produced in one world cycle."""

    time_s: float
    start: Pose2
    odometry: Odometry
    scan: LaserScan | None
    camera: CameraFrame | DetectionSet | None
    ports: dict[str, str] = field(default_factory=dict)


def _pose(p: Pose2) -> list[float]:
    return [p.x_m, p.y_m, p.theta_rad]


def encode_frame(f: SensorFrame) -> bytes:
    o = f.odometry
    d: dict[str, Any] = {
        "v": FRAME_VERSION,
        "t": f.time_s,
        "start": _pose(f.start),
        "odom": [*_pose(o.pose), o.v_mps, o.w_radps, o.stalled, o.battery_v or 0.0],
        "truth": _pose(o.truth) if o.truth else None,
        "scan": None,
        "det": None,
        "img": None,
        "ports": f.ports,
    }
    if f.scan is not None:
        s = f.scan
        d["scan"] = {
            "t": s.stamp_s,
            "a0": s.angle_min_rad,
            "inc": s.angle_increment_rad,
            "max": s.max_range_m,
            "r": np.asarray(s.ranges_m, dtype="<f4").tobytes(),
            "f": np.asarray(
                s.flags if s.flags is not None else np.zeros(len(s.ranges_m)), dtype=np.uint8
            ).tobytes(),
        }
    if isinstance(f.camera, CameraFrame):
        d["img"] = _encode_image(f.camera)
    elif f.camera is not None:
        ds = f.camera
        d["det"] = {
            "t": ds.stamp_s,
            "pan": ds.camera_pan_rad,
            "fov": ds.fov_rad,
            "max": ds.max_range_m,
            "items": [
                [
                    x.bearing_rad,
                    x.range_m if x.range_m is not None else -1.0,
                    x.confidence,
                    x.sigma_bearing_rad,
                    x.sigma_range_m,
                    x.evader,  # several evaders: whose marker (an item of 5 is evader/0's)
                ]
                for x in ds.detections
            ],
        }
    return msgpack.packb(d, use_bin_type=True)


def decode_frame(payload: bytes) -> SensorFrame:
    """Parse a frame; raises :class:`FrameError` on anything malformed."""
    try:
        d = msgpack.unpackb(payload, raw=False)
        if d["v"] != FRAME_VERSION:
            raise FrameError(f"frame version {d['v']!r} unsupported")
        x, y, th, v, w, stalled, batt = d["odom"]
        truth = Pose2(*map(float, d["truth"])) if d["truth"] is not None else None
        odom = Odometry(
            float(d["t"]),
            Pose2(float(x), float(y), float(th)),
            float(v),
            float(w),
            bool(stalled),
            float(batt),
            truth,
        )
        scan = None
        if d["scan"] is not None:
            s = d["scan"]
            ranges = np.frombuffer(s["r"], dtype="<f4").astype(np.float64)
            flags = np.frombuffer(s["f"], dtype=np.uint8).copy()
            if len(flags) != len(ranges):
                raise FrameError("scan flags and ranges differ in length")
            flags.flags.writeable = False
            scan = LaserScan(
                float(s["t"]), float(s["a0"]), float(s["inc"]), readonly(ranges), float(s["max"]), flags
            )
        det = None
        if d["det"] is not None:
            e = d["det"]
            items = tuple(
                Detection(float(b), None if r < 0 else float(r), float(c), float(sb), float(sr),
                          int(k[0]) if k else 0)
                for b, r, c, sb, sr, *k in e["items"]
            )
            det = DetectionSet(float(e["t"]), items, float(e["pan"]), float(e["fov"]), float(e["max"]))
        camera: CameraFrame | DetectionSet | None = det
        if d.get("img") is not None:
            camera = _decode_image(d["img"])
        start = Pose2(*map(float, d["start"]))
        ports = {str(k): str(v) for k, v in d.get("ports", {}).items()}
    except FrameError:
        raise
    except Exception as exc:  # any shape or type error in an untrusted payload
        raise FrameError(f"malformed sensor frame: {exc}") from exc
    if not all(math.isfinite(q) for q in (odom.pose.x_m, odom.pose.y_m, odom.pose.theta_rad)):
        raise FrameError("non-finite odometry")
    return SensorFrame(float(d["t"]), start, odom, scan, camera, ports)


def _encode_image(f: CameraFrame) -> dict[str, Any]:
    ok, png = cv2.imencode(".png", np.ascontiguousarray(f.image))
    if not ok:
        raise FrameError("camera image could not be encoded")
    o = f.optics
    return {
        "t": f.stamp_s,
        "ptz": [f.pan_rad, f.tilt_rad, f.zoom],
        "optics": [o.width_px, o.height_px, o.hfov_wide_rad, o.zoom_ratio, *_pose(o.mount), o.height_m],
        "png": png.tobytes(),
    }


def _decode_image(e: dict[str, Any]) -> CameraFrame:
    image = cv2.imdecode(np.frombuffer(e["png"], dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise FrameError("camera image is not a PNG")
    w, h, hfov, ratio, mx, my, mth, height = e["optics"]
    mount = Pose2(float(mx), float(my), float(mth))
    optics = CameraModel(int(w), int(h), float(hfov), float(ratio), mount, float(height))
    if image.shape[:2] != (optics.height_px, optics.width_px):
        raise FrameError("camera image size differs from its optics")
    image.flags.writeable = False
    pan, tilt, zoom = (float(x) for x in e["ptz"])
    return CameraFrame(float(e["t"]), image, optics, pan, tilt, zoom)


def encode_command(
    v_mps: float | None = None, w_radps: float | None = None, pan_rad: float | None = None
) -> bytes:
    d: dict[str, Any] = {"v": FRAME_VERSION}
    if v_mps is not None and w_radps is not None:
        d["vel"] = [float(v_mps), float(w_radps)]
    if pan_rad is not None:
        d["pan"] = float(pan_rad)
    return msgpack.packb(d, use_bin_type=True)


def decode_command(payload: bytes) -> tuple[tuple[float, float] | None, float | None]:
    """(velocity or None, pan or None); raises :class:`FrameError`."""
    try:
        d = msgpack.unpackb(payload, raw=False)
        if d.get("v") != FRAME_VERSION:
            raise FrameError("command version unsupported")
        vel = d.get("vel")
        pan = d.get("pan")
        out_vel = (float(vel[0]), float(vel[1])) if vel is not None else None
        out_pan = float(pan) if pan is not None else None
    except FrameError:
        raise
    except Exception as exc:
        raise FrameError(f"malformed command: {exc}") from exc
    for q in (*(out_vel or ()), *(() if out_pan is None else (out_pan,))):
        if not math.isfinite(q):
            raise FrameError("non-finite command")
    return out_vel, out_pan
