"""Paper-style figures of a flown encounter: the 3-D path with a dot every 0.1 s, the intruders'
paths and the goal, in the paper's coordinates (offsets from the scenario's base point)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on a CI machine
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ground.scenario.metrics import Trajectory  # noqa: E402

DOT_EVERY_S = 0.1
OWN_COLOUR, INTRUDER_COLOUR, GOAL_COLOUR = "tab:blue", "tab:red", "tab:green"
# each intruder its own colour (the first the paper's red), none the ownship's blue or the goal's green
INTRUDER_COLOURS = (INTRUDER_COLOUR, "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:gray",
                    "darkred", "gold", "indigo")


# beside several ownships (tab10's colours): the intruders in dark ones
FLEET_INTRUDER_COLOURS = ("black", "darkred", "saddlebrown", "darkslategray", "indigo", "darkolivegreen")


def intruder_colour(m: int, palette: tuple[str, ...] = INTRUDER_COLOURS) -> str:
    return palette[m % len(palette)]


def _dots(traj: Trajectory, window_s: float) -> np.ndarray:
    """Indices of one sample every DOT_EVERY_S within the window."""
    t = traj.t_s
    keep = np.flatnonzero(t <= t[0] + window_s + 1e-9)
    grid = np.arange(t[0], t[keep[-1]] + 1e-9, DOT_EVERY_S)
    return np.unique(np.searchsorted(t[keep], grid - 1e-9).clip(0, len(keep) - 1))


def draw(ax, traj: Trajectory, base_ned_m: np.ndarray, title: str, window_s: float) -> None:
    idx = _dots(traj, window_s)
    own = traj.own_pos[idx] - base_ned_m
    ax.plot(own[:, 0], own[:, 1], own[:, 2], "-", color=OWN_COLOUR, lw=0.8)
    ax.scatter(own[:, 0], own[:, 1], own[:, 2], s=6, color=OWN_COLOUR, label="ownship (dot = 0.1 s)")
    for m, name in enumerate(traj.intruder_ids):
        p = traj.intruder_pos[idx, m] - base_ned_m
        ok = ~np.isnan(p[:, 0])
        ax.plot(p[ok, 0], p[ok, 1], p[ok, 2], "-", color=intruder_colour(m), lw=0.8)
        ax.scatter(p[ok, 0], p[ok, 1], p[ok, 2], s=6, color=intruder_colour(m), marker="x", label=name)
    goal = traj.goal[0] - base_ned_m
    ax.scatter(*goal, s=60, color=GOAL_COLOUR, marker="*", label="goal")
    ax.set_xlabel("x = north (m)")
    ax.set_ylabel("y = east (m)")
    ax.set_zlabel("z = down (m)")
    _equal_box(ax, np.vstack([own, goal[None, :]] + [traj.intruder_pos[idx, m] - base_ned_m
                                                     for m in range(len(traj.intruder_ids))]))
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left")


def _equal_box(ax, points: np.ndarray) -> None:
    points = points[~np.isnan(points).any(axis=1)]
    centre = (points.max(0) + points.min(0)) / 2
    half = max(float((points.max(0) - points.min(0)).max()) / 2, 0.5)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] + half, centre[2] - half)  # reversed: up is up on the page


def trajectory_png(path: Path, traj: Trajectory, base_ned_m, title: str, window_s: float) -> None:
    fig = plt.figure(figsize=(6, 5), dpi=110)
    draw(fig.add_subplot(projection="3d"), traj, np.asarray(base_ned_m), title, window_s)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def pair_png(path: Path, runs: list[tuple[str, Trajectory]], base_ned_m, window_s: float) -> None:
    """The paper's layout: one controller above the other."""
    fig = plt.figure(figsize=(6, 4.6 * len(runs)), dpi=110)
    for k, (title, traj) in enumerate(runs):
        draw(fig.add_subplot(len(runs), 1, k + 1, projection="3d"), traj, np.asarray(base_ned_m), title, window_s)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def compare_png(path: Path, runs: list[tuple[str, Trajectory]], base_ned_m, radii_m: float, title: str) -> None:
    """Several controllers on one encounter: top-down (east right, north up), height over time and
    the closest centre distance to any intruder over time (the NMAC line at ``radii_m``); the
    intruders (the same in every run but a pursuer's) in grey from the first run."""
    base = np.asarray(base_ned_m)
    tab, dark = plt.get_cmap("tab10"), plt.get_cmap("Dark2")
    palette = [tab(k) for k in range(10) if k != 7] + [dark(k) for k in (0, 3, 5)]  # no grey: the intruders'
    fig, (top, height, sep) = plt.subplots(1, 3, figsize=(15, 4.8), dpi=100)
    first = runs[0][1]
    for j in range(first.intruder_pos.shape[1]):
        q = first.intruder_pos[:, j] - base
        top.plot(q[:, 1], q[:, 0], "-", color="0.6", lw=2.0, label="intruders" if j == 0 else None)
        height.plot(first.t_s, -q[:, 2], "-", color="0.6", lw=2.0)
    for k, (name, traj) in enumerate(runs):
        c = palette[k % len(palette)]
        p = traj.own_pos - base
        top.plot(p[:, 1], p[:, 0], "-", color=c, lw=1.2, label=name)
        height.plot(traj.t_s, -p[:, 2], "-", color=c, lw=1.2)
        sep.plot(traj.t_s, np.nanmin(traj.separations(), axis=1), "-", color=c, lw=1.2)
    top.scatter(0.0, 0.0, s=30, color="k", marker="o")
    top.scatter(*(first.goal[-1, [1, 0]] - base[[1, 0]]), s=80, color="k", marker="*", label="goal")
    top.set_xlabel("east (m)")
    top.set_ylabel("north (m)")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(fontsize=7, loc="best")
    height.set_xlabel("t (s)")
    height.set_ylabel("height above the start's level (m)")
    sep.axhline(radii_m, color="k", ls="--", lw=0.8, label="NMAC")
    sep.set_xlabel("t (s)")
    sep.set_ylabel("closest intruder, centre distance (m)")
    sep.set_ylim(0.0, max(3.0, radii_m * 3))
    sep.legend(fontsize=7)
    for ax in (top, height, sep):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def fleet_png(path: Path, trajs: dict[str, Trajectory], base_ned_m, title: str) -> None:
    """Every aircraft of a run with several ownships in one picture: top-down (east right, north up)
    and 3-D; each ownship in its own colour from its start (circle) to its goal (star), a dot every
    0.1 s, each intruder in a colour of its own (crosses)."""
    base = np.asarray(base_ned_m)
    colours = plt.get_cmap("tab10")
    fig = plt.figure(figsize=(11, 5), dpi=110)
    top, side = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2, projection="3d")
    first = next(iter(trajs.values()))
    own_ids = list(trajs)
    for k, (oid, traj) in enumerate(trajs.items()):
        idx = _dots(traj, float(traj.t_s[-1] - traj.t_s[0]))
        p = traj.own_pos[idx] - base
        c = colours(k % 10)
        top.plot(p[:, 1], p[:, 0], "-", color=c, lw=0.8)
        top.scatter(p[:, 1], p[:, 0], s=4, color=c, label=oid)
        top.scatter(p[0, 1], p[0, 0], s=30, color=c, marker="o")
        top.scatter(*(traj.goal[0, [1, 0]] - base[[1, 0]]), s=60, color=c, marker="*")
        side.plot(p[:, 0], p[:, 1], p[:, 2], "-", color=c, lw=0.8)
        side.scatter(p[:, 0], p[:, 1], p[:, 2], s=4, color=c)
    idx = _dots(first, float(first.t_s[-1] - first.t_s[0]))
    intruders = [(m, name) for m, name in enumerate(first.intruder_ids) if name not in own_ids]
    for k, (m, name) in enumerate(intruders):
        p = first.intruder_pos[idx, m] - base
        ok = ~np.isnan(p[:, 0])
        colour = intruder_colour(k, FLEET_INTRUDER_COLOURS)
        top.plot(p[ok, 1], p[ok, 0], "x-", color=colour, lw=0.8, ms=3, label=name)
        side.plot(p[ok, 0], p[ok, 1], p[ok, 2], "x-", color=colour, lw=0.8, ms=3)
    top.set_xlabel("y = east (m)")
    top.set_ylabel("x = north (m)")
    top.set_aspect("equal")
    top.grid(alpha=0.3)
    top.legend(fontsize=6, loc="upper right")
    side.set_xlabel("x = north (m)")
    side.set_ylabel("y = east (m)")
    side.set_zlabel("z = down (m)")
    _equal_box(side, np.vstack([t.own_pos - base for t in trajs.values()]))
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
