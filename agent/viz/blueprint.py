"""The viewer's default layout, sent with every recording (a Rerun blueprint).

The world takes most of the window: the building, true and estimated poses, paths, lasers
(``world/**``); the belief and SLAM map layers (``world/layers/...``, see
:mod:`agent.viz.rerun_viz`) are in that view but hidden (tick the eye in the blueprint panel to
show them) and each has its own tab, on the floor plan, with a colormap made for it. Beside the
world: the pursuers' camera images (when a camera detector runs), the events log and, small at
the bottom, the health plots. True robot labels are hidden in the world view (the estimated
poses carry the name and role), so labels do not sit on top of each other.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun as rr
import rerun.blueprint as rrb

from agent.types import RobotId, Role

LAYERS = "world/layers"
BELIEF_LAYER = f"{LAYERS}/belief"
SLAM_LAYER = f"{LAYERS}/team_map"
CAMERAS = "cameras"
WORLD_SHARE, SIDE_SHARE = 3.0, 1.0  # the world view gets three quarters of the width


def _floor_plan_view(name: str, layer: str, team: Sequence[RobotId]) -> rrb.Spatial2DView:
    """The floor plan, one layer and where the robots are (labelled by their estimated poses)."""
    poses = [f"+ /world/agents/{r.role.value}{r.number}/role" for r in team]
    return rrb.Spatial2DView(
        name=name,
        origin="/",
        contents=["+ /world/map/**", f"+ /{layer}/**", "+ /world/truth/robots", *poses],
        overrides={"world/truth/robots": rr.Points2D.from_fields(show_labels=False)},
    )


def blueprint(team: Sequence[RobotId] = (), cameras: bool = False) -> rrb.Blueprint:
    """The default layout for a game of ``team`` (its pursuers' camera panes when ``cameras``)."""
    world = rrb.Spatial2DView(
        name="world",
        origin="/",
        contents=["+ /world/**"],
        overrides={
            LAYERS: rrb.EntityBehavior(visible=False),
            "world/truth/robots": rr.Points2D.from_fields(show_labels=False),
        },
    )
    main = rrb.Tabs(
        world,
        _floor_plan_view("belief (where the evader may be)", BELIEF_LAYER, team),
        _floor_plan_view("SLAM team maps", SLAM_LAYER, team),
        active_tab=0,
    )
    side: list[rrb.Container | rrb.View] = []
    shares: list[float] = []
    pursuers = sorted(r for r in team if r.role is Role.PURSUER)
    if cameras and pursuers:
        views = [
            rrb.Spatial2DView(name=f"camera {r}", origin=f"/{CAMERAS}/{r.role.value}{r.number}")
            for r in pursuers
        ]
        side.append(rrb.Grid(*views) if len(views) > 1 else views[0])
        shares.append(2.0)
    side.append(rrb.TextLogView(name="events", origin="/events"))
    shares.append(3.0)
    side.append(rrb.TimeSeriesView(name="health", origin="/health"))
    shares.append(1.0)
    return rrb.Blueprint(
        rrb.Horizontal(
            main, rrb.Vertical(*side, row_shares=shares), column_shares=[WORLD_SHARE, SIDE_SHARE]
        ),
        # the blueprint panel stays open: it is where the hidden layers are switched on
        rrb.SelectionPanel(state="collapsed"),
    )
