"""Figures of navigation: one episode, and the task obstacle with the path around it.

Both draw the kitchen from above with `slapjax.sim.draw.draw_kitchen`, under a
grey layer of the cells the robot's inflated footprint keeps it out of, with
the robot's own view beside the map. A mixture run's episode draws every
predicted mode with its weight as a label (the one it went to in red, the others
in purple); a multi-station task draws every true station's success disc.
"""

from __future__ import annotations

import numpy as np

from slapjax import files
from slapjax.navigation.episodes import SUCCESS_RADIUS, Episode, success_radius
from slapjax.navigation.grid import Grid
from slapjax.sim.draw import draw_kitchen


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(9, 5.2))
    return fig, fig.add_axes([0.06, 0.1, 0.62, 0.8])


def _draw_kitchen(ax, kitchen, grid: Grid):
    """The kitchen over its grid's inflated cells, with a legend entry for the inflation."""
    import matplotlib.patches as mpatches

    Lx, Ly = grid.size
    ax.imshow(
        np.where(grid.inflated, 0.88, 1.0),
        cmap="gray",
        vmin=0,
        vmax=1,
        origin="lower",
        extent=(0, Lx, 0, Ly),
        interpolation="nearest",
    )
    draw_kitchen(ax, kitchen)
    ax.add_patch(
        mpatches.Rectangle((0, 0), 0, 0, color="0.88", label=f"inflated by {grid.radius:g} m robot")
    )
    ax.set_xlim(-0.1, Lx + 0.1)
    ax.set_ylim(-0.1, Ly + 0.1)


def _circle(ax, centre, r, **kw):
    import matplotlib.patches as mpatches

    ax.add_patch(mpatches.Circle(tuple(centre), r, **kw))


def _robot(ax, xy, yaw, label):
    ax.plot(*xy, "o", color="k", ms=6, label=label)
    ax.arrow(
        *xy,
        0.35 * np.cos(yaw),
        0.35 * np.sin(yaw),
        width=0.03,
        color="k",
        length_includes_head=True,
    )


def _view(fig, image, first=False):
    iax = fig.add_axes([0.70, 0.52, 0.27, 0.38])
    iax.imshow(image)
    iax.set_title("robot's view (the first)" if first else "robot's view", fontsize=8)
    iax.axis("off")


def _draw_modes(ax, e: Episode):
    """Every predicted mode: 1σ and 2σ discs, its mean, its weight; the goal's mode in red."""
    weights, means, sigmas = e.pred_modes
    labelled = set()
    for k, (w, m, s) in enumerate(zip(weights, means, sigmas, strict=True)):
        goal = k == e.goal_mode
        colour = "tab:red" if goal else "tab:purple"
        which = "the goal's mode" if goal else "other modes"
        for n, a in ((1, 0.25), (2, 0.12)):
            label = "_" if (goal, n) in labelled else f"predicted {n}σ ({which})"
            labelled.add((goal, n))
            _circle(ax, m, n * s, color=colour, alpha=a * (0.4 + 0.6 * float(w)), label=label)
        ax.plot(*m, "x", color=colour, ms=8, mew=2)
        ax.annotate(
            f"w={float(w):.2f}", m, xytext=(5, 4), textcoords="offset points", fontsize=7,
            color=colour,
        )  # fmt: skip


def plot_episode(e: Episode, kitchen, grid: Grid, path: str) -> None:
    """The map of one episode (paths, goal, true and predicted regions, start) and its view."""
    fig, ax = _figure()
    _draw_kitchen(ax, kitchen, grid)
    if e.shortest_path is not None:
        ax.plot(
            *e.shortest_path.T, "--", color="tab:green", lw=1.2, label="shortest to true region"
        )
    if e.plan.reachable:
        ax.plot(*e.plan.path.T, "-", color="tab:blue", lw=2, label="robot path")
        ax.plot(*e.plan.goal, "s", color="tab:blue", ms=6, label="goal")
    if e.true_modes is None:
        _circle(
            ax,
            e.true_mean,
            success_radius(e.true_sigma),
            fill=False,
            ec="tab:green",
            lw=1.5,
            label="success disc (true)",
        )
        ax.plot(*e.true_mean, "*", color="tab:green", ms=10)
    else:
        for i, (name, c) in enumerate(zip(e.true_stations, e.true_modes, strict=True)):
            label = f"success discs (true, {len(e.true_modes)} stations)" if i == 0 else "_"
            _circle(ax, c, SUCCESS_RADIUS, fill=False, ec="tab:green", lw=1.5, label=label)
            ax.plot(*c, "*", color="tab:green", ms=10)
            ax.annotate(
                name, c, xytext=(4, -10), textcoords="offset points", fontsize=7, color="tab:green"
            )
    if e.pred_modes is None:
        for k, a in ((1, 0.25), (2, 0.12)):
            _circle(
                ax, e.pred_mean, k * e.pred_sigma, color="tab:red", alpha=a, label=f"predicted {k}σ"
            )
        ax.plot(*e.pred_mean, "x", color="tab:red", ms=8, mew=2)
    else:
        _draw_modes(ax, e)
    _robot(ax, e.start, e.start_yaw, "start")
    for i in range(1, e.look_around):  # the other headings of a robot that looked around
        yaw = e.start_yaw + 2 * np.pi * i / e.look_around
        ax.annotate(
            "",
            xy=tuple(e.start + 0.3 * np.array([np.cos(yaw), np.sin(yaw)])),
            xytext=tuple(e.start),
            arrowprops=dict(arrowstyle="->", color="0.4", lw=1),
        )
    verdict = "success" if e.success else "miss"
    views = "" if e.look_around == 1 else f" ({e.look_around} views fused)"
    ax.set_title(
        f"{e.kitchen}: “{e.task}”{views} — {verdict}, end {e.final_distance:.2f} m from truth",
        fontsize=9,
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 0.45), fontsize=7, frameon=False)
    if e.image is not None:
        _view(fig, e.image, first=e.look_around > 1)
    files.atomic_save_figure(fig, path, dpi=120)


def plot_obstacle(demo: dict, kitchen, path: str, title: str) -> None:
    """The task obstacle of `task_obstacles.obstacle_demo`, the paths with and without it."""
    obs = demo["obstacle"]
    fig, ax = _figure()
    _draw_kitchen(ax, kitchen, demo["grid"])
    hull = obs.hull_world
    ax.fill(
        *hull.T, color="tab:orange", alpha=0.3, label=f"task obstacle (hull, {obs.sigma_bound:g}σ)"
    )
    for poly in getattr(obs.union_world, "geoms", [obs.union_world]):
        ax.plot(*np.asarray(poly.exterior.coords).T, color="tab:red", lw=1, label="_")
    ax.plot([], [], color="tab:red", lw=1, label="bounded regions (union)")
    ax.plot([], [], "x", color="tab:red", ms=7, mew=2, label="predicted means")
    true_modes = demo.get("true_modes") or [None] * len(demo["true"])
    for i, ((m, s), stations) in enumerate(zip(demo["true"], true_modes, strict=True)):
        # A multi-station task: every station's disc instead of the task table's one region.
        discs = (
            [(m, success_radius(s))]
            if stations is None
            else [(c, SUCCESS_RADIUS) for c in stations]
        )
        for j, (c, r) in enumerate(discs):
            label = "true region (success disc)" if i == 0 and j == 0 else "_"
            _circle(ax, c, r, fill=False, ec="tab:green", lw=1.5, label=label)
            ax.plot(*c, "*", color="tab:green", ms=9)
    mixture = demo.get("modes", 1) > 1
    tasks = range(len(obs.centres)) if obs.tasks is None else obs.tasks
    for i, (c, t) in enumerate(zip(obs.to_world(obs.centres), tasks, strict=True)):
        ax.plot(*c, "x", color="tab:red", ms=8, mew=2)
        label = f"“{demo['texts'][int(t)]}”"
        if mixture:
            label += f" w={float(obs.weights[i]):.2f}"
        ax.annotate(
            label, c, xytext=(4, 4), textcoords="offset points", fontsize=7, color="tab:red"
        )
    if demo["direct"] is not None:
        ax.plot(*demo["direct"].path.T, ":", color="0.3", lw=1.5, label="path ignoring it")
        ax.plot(*demo["around"].path.T, "-", color="tab:blue", lw=2, label="path avoiding it")
    _robot(ax, demo["view"], demo["yaw"], "robot (view)")
    ax.set_title(f"task obstacle for “{title}” ({kitchen.key})", fontsize=9)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 0.45), fontsize=7, frameon=False)
    _view(fig, demo["image"])
    files.atomic_save_figure(fig, path, dpi=120)
