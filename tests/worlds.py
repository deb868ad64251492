"""Small worlds shared by the tests."""

from __future__ import annotations

import numpy as np

from agent.maps.grid import FREE, OCCUPIED, OccupancyGrid


def box_room(w_m: float = 10.0, h_m: float = 6.0, res: float = 0.05) -> OccupancyGrid:
    """A closed rectangular room, walls one cell thick on the border."""
    data = np.full((round(h_m / res), round(w_m / res)), FREE, dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return OccupancyGrid(data, res, 0.0, 0.0, name="box")
