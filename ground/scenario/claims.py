"""The paper's claims and how a pair of runs is judged against them (pure).

Each scenario names its claim (``[scenario] claim``) and two runs: the first controller and the
second, the one the paper says does better. :func:`verdict` is the one judgement `cmpc scenario
paper` and `cmpc scenario study` both use; :func:`evidence` gives the numbers it rests on.
"""

from __future__ import annotations

SUPPORTED, PARTLY, NOT_SUPPORTED = "supported", "partly supported", "not supported"
VERDICTS = (SUPPORTED, PARTLY, NOT_SUPPORTED)
SETTLED_SPEED_M_S = 0.05  # "comes to rest": mean speed over the second half of the run below this
LOOPING_SPEED_M_S = 0.1   # "keeps looping": faster than this over the second half, and twice the other's

CLAIM_TEXT = {"less-perturbed": "the CMPC is less perturbed and earlier to the goal than the MPC",
              "smaller-goal-deviation": "the CMPC keeps a smaller mean deviation from its hold point than the MPC",
              "loops": "with a ballistic contingency the vehicle keeps looping; with a constant-velocity one it "
                       "comes to rest"}

# claim -> (evidence key, what it is): the differences are second minus first
EVIDENCE = {"less-perturbed": (("time_to_goal_diff_s", "time to goal, CMPC minus MPC (s)"),
                               ("path_length_diff_m", "path length, CMPC minus MPC (m)")),
            "smaller-goal-deviation": (("mean_goal_deviation_diff_m", "mean goal deviation, CMPC minus MPC (m)"),),
            "loops": (("ballistic_speed_m_s", "ballistic contingency: mean speed, second half (m/s)"),
                      ("constant_velocity_speed_m_s", "constant-velocity contingency: mean speed, second half "
                                                      "(m/s)"))}


def evidence(claim: str, first: dict, second: dict) -> dict[str, float | None]:
    """The numbers the claim on ``claim`` rests on, from two runs' metrics (None: not defined, e.g.
    a run that never reached its goal)."""
    if claim == "less-perturbed":
        ta, tb = first["time_to_goal_s"], second["time_to_goal_s"]
        return {"time_to_goal_diff_s": None if ta is None or tb is None else tb - ta,
                "path_length_diff_m": second["path_length_m"] - first["path_length_m"]}
    if claim == "smaller-goal-deviation":
        return {"mean_goal_deviation_diff_m": second["mean_goal_deviation_m"] - first["mean_goal_deviation_m"]}
    if claim == "loops":
        return {"ballistic_speed_m_s": second["mean_speed_second_half_m_s"],
                "constant_velocity_speed_m_s": first["mean_speed_second_half_m_s"]}
    raise ValueError(f"unknown claim {claim!r}")


def verdict(claim: str, first: dict, second: dict) -> tuple[str, str]:
    """(supported | partly supported | not supported, why) for ``claim`` judged on two runs'
    metrics; ``second`` is the run the paper says does better. A claim has parts (earlier *and* less
    perturbed, say): all hold is supported, some partly; a collision of ``second`` is never support."""
    a, b = first, second
    if claim == "less-perturbed":
        ta, tb = a["time_to_goal_s"], b["time_to_goal_s"]
        parts = (tb is not None and (ta is None or tb < ta), b["path_length_m"] < a["path_length_m"])
        why = (f"time to goal {_seconds(tb)} vs {_seconds(ta)} ({'earlier' if parts[0] else 'not earlier'}); "
               f"path {b['path_length_m']:.2f} m vs {a['path_length_m']:.2f} m "
               f"({'less' if parts[1] else 'not less'} perturbed)")
    elif claim == "smaller-goal-deviation":
        parts = (b["mean_goal_deviation_m"] < a["mean_goal_deviation_m"],)
        why = (f"mean goal deviation {b['mean_goal_deviation_m']:.3f} m vs {a['mean_goal_deviation_m']:.3f} m; "
               f"returns to within 0.1 m of the goal {b['goal_crossings']} vs {a['goal_crossings']} times")
    elif claim == "loops":
        va, vb = a["mean_speed_second_half_m_s"], b["mean_speed_second_half_m_s"]
        parts = (vb > LOOPING_SPEED_M_S and vb > 2 * va, va <= SETTLED_SPEED_M_S)
        why = (f"mean speed over the second half: ballistic contingency {vb:.3f} m/s "
               f"({'keeps moving' if parts[0] else 'does not keep moving'}), constant-velocity contingency "
               f"{va:.3f} m/s ({'comes to rest' if parts[1] else 'does not come to rest'}; rest means below "
               f"{SETTLED_SPEED_M_S} m/s)")
    else:
        raise ValueError(f"unknown claim {claim!r}")
    if b["collided"]:
        return NOT_SUPPORTED, why + "; and it collided"
    return (SUPPORTED if all(parts) else PARTLY if any(parts) else NOT_SUPPORTED), why


def _seconds(t: float | None) -> str:
    return "never" if t is None else f"{t:.3f} s" if abs(t) < 10 else f"{t:.1f} s"
