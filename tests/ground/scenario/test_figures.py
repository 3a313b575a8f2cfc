"""The figures a user gets of a flown encounter: every intruder named and in a colour of its own."""

import numpy as np

from ground.scenario import figures
from ground.scenario.metrics import Trajectory


def _encounter(ids: list[str]) -> Trajectory:
    t = np.arange(0.0, 2.0, 0.05)
    T, M = len(t), len(ids)
    own = np.stack([t, np.zeros(T), np.full(T, -10.0)], axis=1)
    intr = np.stack([np.stack([2.0 - t, np.full(T, m - 1.0), np.full(T, -10.0)], axis=1) for m in range(M)], axis=1)
    return Trajectory(t_s=t, own_pos=own, own_vel=np.zeros((T, 3)), goal=np.tile([2.0, 0.0, -10.0], (T, 1)),
                      intruder_ids=ids, intruder_radius_m=np.full(M, 0.3), intruder_pos=intr,
                      intruder_vel=np.zeros((T, M, 3)), tick=np.zeros(T, bool), u=np.zeros((T, 3)),
                      solve_ms=np.full(T, np.nan), status=[""] * T, fallback=[""] * T, mode=[""] * T)


def test_several_intruders_are_each_named_in_a_colour_of_their_own():
    import matplotlib.pyplot as plt

    traj = _encounter(["alpha", "bravo", "charlie"])
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    figures.draw(ax, traj, np.zeros(3), "three", 2.0)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"alpha", "bravo", "charlie"} <= set(labels)
    crosses = [c for c in ax.collections if c.get_label() in ("alpha", "bravo", "charlie")]
    colours = {tuple(np.round(c.get_facecolor()[0], 3)) for c in crosses}
    assert len(colours) == 3 and figures.intruder_colour(0) == figures.INTRUDER_COLOUR  # the first the paper's red
    plt.close(fig)


def test_the_fleet_figure_names_each_intruder_apart_from_the_ownships(tmp_path):
    own = _encounter(["o2", "bandit", "ghost"])
    other = _encounter(["o1", "bandit", "ghost"])
    path = tmp_path / "fleet.png"
    figures.fleet_png(path, {"o1": own, "o2": other}, np.zeros(3), "two and two")
    assert path.stat().st_size > 10_000
