"""A synthetic kitchen seen from above, for every plot that shows one.

Evaluation maps and navigation figures draw the room through `draw_kitchen`,
so the two agree on what a station looks like.
"""

from __future__ import annotations

import numpy as np

FLOOR_BOX_TOP = 1.2  # m: boxes starting below this are what one walks into (Kitchen.occupancy)


def draw_kitchen(ax, kitchen, *, floor_only: bool = True, label_size: float = 6) -> None:
    """Walls, the boxes a person walks into (coloured by station) and station names.

    `kitchen` is a `slapjax.sim.world.Kitchen`; `floor_only=False` also draws
    wall cabinets and hoods. Sets equal aspect and metre labels; leaves limits
    to the caller.
    """
    import matplotlib.patches as mpatches

    lx, ly = float(kitchen.size[0]), float(kitchen.size[1])
    for box in kitchen.boxes:
        if floor_only and box.lo[2] >= FLOOR_BOX_TOP:
            continue
        colour = box.material.rgb if box.station else (0.55, 0.55, 0.55)
        ax.add_patch(
            mpatches.Rectangle(
                box.lo[:2],
                *(np.asarray(box.hi[:2]) - np.asarray(box.lo[:2])),
                facecolor=colour,
                edgecolor="k",
                lw=0.5,
                alpha=0.85,
            )
        )
    for name, station in kitchen.stations.items():
        centre = station.centre
        ax.text(
            centre[0],
            centre[1],
            name.replace("_", "\n"),
            ha="center",
            va="center",
            fontsize=label_size,
            color="k",
            bbox=dict(boxstyle="round,pad=0.1", fc="white", alpha=0.7, lw=0),
        )
    ax.add_patch(mpatches.Rectangle((0, 0), lx, ly, fill=False, edgecolor="k", lw=2))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
