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
        ax.plot(p[ok, 0], p[ok, 1], p[ok, 2], "-", color=INTRUDER_COLOUR, lw=0.8)
        ax.scatter(p[ok, 0], p[ok, 1], p[ok, 2], s=6, color=INTRUDER_COLOUR, marker="x",
                   label=name if m == 0 else None)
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
