"""Camera-based evader detection inside the simulated world (``--detector camera``).

Every pursuer gets a :class:`~sim_agent.world.camera.SimCamera`: it renders the world from the
robot's camera (the evader carries the paper's yellow marker; posters of similar colours hang
near walls as distractors; walking people are person-height cylinders in clothes colours,
some close to the marker's hue). The world hands the frames to the robots' simulated camera
drivers; the agent's perception stage runs the real marker detector on them with its own
laser scan, exactly as on a robot.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from agent.types import CameraFrame, Pose2, RobotId, Role
from sim_agent.world.camera import SimCamera, SimCameraConfig, WorldView
from sim_agent.world.camera_render import Distractor, MarkerPanel, RenderedRobot
from sim_agent.world.people import LEGS_M, Person

if TYPE_CHECKING:
    from sim_agent.world.simulator import World

POSTER_COLOURS = ((0, 170, 250), (0, 200, 235), (30, 140, 255))  # BGR: orange to yellow
MARKER_SV = (255, 245)  # other evaders' markers: saturated and bright as the yellow (0, 215, 245)


def marker_panel(number: int, hues: tuple[int, ...]) -> MarkerPanel:
    """Evader ``number``'s marker: the paper's yellow for evader 0, else a panel of its hue
    (``game.marker_hues``, OpenCV 0-179) at the yellow's saturation and brightness."""
    if number == 0 or number >= len(hues):
        return MarkerPanel()
    hsv = np.array([[[hues[number], *MARKER_SV]]], dtype=np.uint8)
    b, g, r = (int(v) for v in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0])
    return MarkerPanel(color_bgr=(b, g, r))


def rendered_person(q: Person) -> list[RenderedRobot]:
    """A person as the camera draws them: a shirt-coloured cylinder of their height with
    trouser-coloured legs painted over its lower part (same place, so painted right after)."""
    at = Pose2(q.x_m, q.y_m, 0.0)
    return [
        RenderedRobot(at, q.radius_m, q.height_m, q.shirt_bgr),
        RenderedRobot(at, q.radius_m, LEGS_M, q.trousers_bgr),
    ]


def place_distractors(
    clearance_m: np.ndarray, grid_origin: tuple[float, float], res: float, n: int, rng: np.random.Generator
) -> list[Distractor]:
    """``n`` posters at free cells 15-30 cm from a wall (seeded), 0.3-0.6 m above the floor."""
    rows, cols = np.nonzero((clearance_m > 0.15) & (clearance_m < 0.3))
    if n <= 0 or len(rows) == 0:
        return []
    pick = rng.choice(len(rows), size=min(n, len(rows)), replace=False)
    out = []
    for k in pick:
        x = grid_origin[0] + (cols[k] + 0.5) * res
        y = grid_origin[1] + (rows[k] + 0.5) * res
        colour = POSTER_COLOURS[int(rng.integers(len(POSTER_COLOURS)))]
        out.append(
            Distractor(
                float(x),
                float(y),
                float(rng.uniform(0.15, 0.35)),
                float(rng.uniform(0.15, 0.3)),
                float(rng.uniform(0.25, 0.6)),
                colour,
            )
        )
    return out


class RenderedCameras:
    """The world's camera pipeline: one rendering camera per pursuer."""

    def __init__(self, world: World, seed: int, frame_period_s: float, n_distractors: int) -> None:
        self.world = world
        rng = np.random.default_rng([seed, 7])
        g = world.grid
        self.distractors = place_distractors(
            world.clearance, (g.origin_x_m, g.origin_y_m), g.resolution_m, n_distractors, rng
        )
        # the world decides when a frame is due; the camera must not skip one on rounding
        cfg = SimCameraConfig(frame_period_s=0.5 * frame_period_s)
        self.cameras = {
            rid: SimCamera(lambda rid=rid: self.view(rid), cfg, seed=int(rng.integers(2**31)))
            for rid in sorted(world.robots)
            if rid.role is Role.PURSUER
        }

    def view(self, rid: RobotId) -> WorldView:
        """What ``rid``'s camera sees of the world now (the evader carries the marker)."""
        w = self.world
        me = w.robots[rid]
        others = [
            RenderedRobot(o.pose, o.radius_m, marker=marker_panel(o.rid.number, w.marker_hues)
                          if o.rid.role is Role.EVADER and o.rid not in w.left else None)
            for o in w.robots.values()
            if o.rid != rid
        ]
        for q in w.people:
            others += rendered_person(q)
        return WorldView(w.time_s, w.grid, me.pose, others, self.distractors)

    def frame(self, rid: RobotId, pan_rad: float) -> CameraFrame | None:
        """Aim ``rid``'s camera and take a frame if one is due (sim time)."""
        cam = self.cameras[rid]
        cam.point(pan_rad, 0.0, 0.0)
        frames = cam.poll()
        return frames[-1] if frames else None
