"""`cmpc campaign report`: rates, risk ratios and where the avoidance fails (pure but for the figure).

    records -> per controller P(NMAC), P(LoWC) with 95 % Wilson intervals
            -> risk ratios with 95 % intervals from a paired bootstrap over encounters (each resample
               keeps an encounter's controllers together): each controller against none, the CMPC
               against the MPC and against each autopilot's own avoidance, each against the oracle
            -> the same against none over the encounters the oracle avoids (its NMACs stand for the
               encounters this vehicle cannot avoid)
            -> the encounters with an NMAC under one side of a ratio only (where a ratio comes from)
            -> NMACs per bin of each sampled parameter, the closest encounters (and the CMPC's closest
               that the MPC passes), throughput
            -> summary.json, report.md, miss_cdf.png

A risk ratio is P(event | A) / P(event | B) over the same encounters. With no event under B it is
undefined (null, with a note). With none under A the bootstrap collapses to [0, 0], so the upper
bound then is A's Wilson upper bound over B's Wilson lower bound: conservative, and stated.
"""

from __future__ import annotations

import json
import math
import zlib
from pathlib import Path

import numpy as np

from ground.campaign.run import WELL_CLEAR_MARGIN_M
from ground.progress import duration_text
from ground.scenario.flown import FLOWN

Z95 = 1.959963984540054
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 20261218
WORST = 10
AUTOPILOTS = ("px4-", "ap-")  # the autopilots' own avoidance: the campaign controllers named so


def ratios_of(controllers: tuple[str, ...]) -> list[tuple[str, str]]:
    """The risk ratios a report gives for ``controllers`` (those whose two sides were flown)."""
    out = [(c, "none") for c in controllers if c != "none"]
    if "goto" in controllers:  # the autopilots against their own unmitigated flight too
        out += [(c, "goto") for c in controllers if c.startswith(AUTOPILOTS)]
    robust = tuple(c for c in controllers if c.startswith("cmpc") and c in FLOWN and FLOWN[c].config)
    for x in ("cmpc", *robust):  # the paper's and the robust CMPCs against the MPCs, the CMPC, the autopilots
        out += [(x, c) for c in controllers
                if c != x and (c == "cmpc" or c == "mpc" or c.startswith("mpc-") or c.startswith(AUTOPILOTS))]
    if "oracle" in controllers:
        out += [(c, "oracle") for c in controllers if c not in ("oracle", "none", "goto")]
    return [(a, b) for a, b in out if a in controllers and b in controllers]


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def risk_ratio(a: np.ndarray, b: np.ndarray, rng: np.random.Generator,
               resamples: int = BOOTSTRAP_RESAMPLES) -> dict:
    """The risk ratio mean(a) / mean(b) of paired 0/1 outcomes (one pair per encounter) and its
    95 % interval from a paired bootstrap."""
    n = len(a)
    ka, kb = int(a.sum()), int(b.sum())
    if n == 0 or kb == 0:
        return {"ratio": None, "ci95": [None, None], "events": [ka, kb],
                "note": "no event without it: the ratio is undefined"}
    ratio = ka / kb
    if ka == 0:  # the bootstrap collapses to [0, 0]; both Wilson bounds at their worst instead
        hi = wilson(0, n)[1] / wilson(kb, n)[0]
        return {"ratio": 0.0, "ci95": [0.0, hi], "events": [ka, kb],
                "note": "no event with it: the upper bound is its Wilson upper bound over the other's Wilson "
                        "lower bound"}
    idx = rng.integers(0, n, size=(resamples, n))
    num, den = a[idx].sum(axis=1), b[idx].sum(axis=1)
    ok = den > 0
    lo, hi = np.percentile(num[ok] / den[ok], [2.5, 97.5])
    dropped = resamples - int(ok.sum())
    note = f"{dropped} of {resamples} resamples without an event in the denominator left out" if dropped else ""
    return {"ratio": ratio, "ci95": [float(lo), float(hi)], "events": [ka, kb], "note": note}


def paired(records: list[dict], controllers: tuple[str, ...]) -> dict[int, dict[str, dict]]:
    """encounter -> controller -> record, for the encounters flown with every one of ``controllers``."""
    by: dict[int, dict[str, dict]] = {}
    for r in records:
        by.setdefault(int(r["encounter"]), {})[r["controller"]] = r
    return {k: v for k, v in sorted(by.items()) if all(c in v for c in controllers)}


def oracle_avoided(records: list[dict]) -> dict[int, bool]:
    """encounter -> whether the oracle flew it without an NMAC (for the encounters it flew)."""
    return {int(r["encounter"]): not r["nmac"] for r in records if r["controller"] == "oracle"}


def summarize(records: list[dict], controllers: tuple[str, ...]) -> dict:
    """summary.json (the output contract)."""
    pairs = paired(records, controllers)
    out: dict = {"encounters": len(pairs), "controllers": {}, "risk_ratios": {}, "risk_ratios_oracle_avoided": {},
                 "encounters_per_core_hour": {}, "notes": []}
    for c in controllers:
        rows = [p[c] for p in pairs.values()]
        n = len(rows)
        nmac, lowc = sum(r["nmac"] for r in rows), sum(r["lowc"] for r in rows)
        out["controllers"][c] = {"n": n, "nmac": nmac, "p_nmac": nmac / n if n else None,
                                 "p_nmac_ci95": list(wilson(nmac, n)), "lowc": lowc,
                                 "p_lowc": lowc / n if n else None, "p_lowc_ci95": list(wilson(lowc, n))}
        wall = sum(r["wall_s"] for r in rows)
        out["encounters_per_core_hour"][c] = n / (wall / 3600.0) if wall > 0 else None
    avoidable = oracle_avoided(records)
    subsets = [("risk_ratios", ratios_of(controllers), list(pairs.values()))]
    if "oracle" in controllers:
        out["oracle_avoided"] = sum(avoidable[k] for k in pairs)
        if "none" in controllers:
            subsets.append(("risk_ratios_oracle_avoided",
                            [(c, "none") for c in controllers if c not in ("none", "oracle")],
                            [p for k, p in pairs.items() if avoidable[k]]))
    for s, (key, ratios, rows) in enumerate(subsets):
        for a, b in ratios:
            ev = {}
            for e, event in enumerate(("nmac", "lowc")):
                # each interval its own stream, named by its ratio: one does not move when others are added
                rng = np.random.default_rng([BOOTSTRAP_SEED, s, zlib.crc32(f"{a}/{b}".encode()), e])
                xa = np.array([p[a][event] for p in rows], float)
                xb = np.array([p[b][event] for p in rows], float)
                ev[event] = risk_ratio(xa, xb, rng)
            out[key][f"{a}/{b}"] = {"nmac": ev["nmac"]["ratio"], "nmac_ci95": ev["nmac"]["ci95"],
                                    "lowc": ev["lowc"]["ratio"], "lowc_ci95": ev["lowc"]["ci95"],
                                    "events": {k: v["events"] for k, v in ev.items()}}
            for event, v in ev.items():
                if v["note"]:
                    where = " (encounters the oracle avoids)" if s else ""
                    out["notes"].append(f"{a}/{b} {event}{where}: {v['note']}")
    out["discordant"] = _discordant(pairs, ratios_of(controllers))
    out["pursued"] = _pursued(pairs, controllers)
    out["cost"] = _cost(pairs, controllers)
    out["acted"] = {c: sum(p[c]["avoidance_actions"] > 0 for p in pairs.values()) for c in controllers
                    if all("avoidance_actions" in p[c] for p in pairs.values())}  # the autopilots' own avoidance
    return out


def _discordant(pairs: dict[int, dict[str, dict]], ratios: list[tuple[str, str]]) -> list[dict]:
    """For each ratio a/b between two avoiders (not against none, goto or the oracle): the encounters
    with an NMAC under one side only, and in those under a only, both sides' closest approach
    (median m): where a pair's ratio comes from, encounter by encounter."""
    out = []
    for a, b in ratios:
        if {a, b} & {"none", "goto", "oracle"}:
            continue
        only_a = [p for p in pairs.values() if p[a]["nmac"] and not p[b]["nmac"]]
        closest = {}
        for side, c in (("a", a), ("b", b)):
            seps = [p[c]["min_separation_m"] for p in only_a if p[c]["min_separation_m"] is not None]
            closest[side] = float(np.median(seps)) if seps else None
        out.append({"a": a, "b": b, "only_a": len(only_a),
                    "only_b": sum(p[b]["nmac"] and not p[a]["nmac"] for p in pairs.values()),
                    "closest_m_median_where_only_a": closest})
    return out


def _pursued(pairs: dict[int, dict[str, dict]], controllers: tuple[str, ...]) -> dict:
    """NMACs of each controller in the encounters with at least one pursuing intruder, and without."""
    out = {}
    for name, want in (("with_pursuer", True), ("without_pursuer", False)):
        rows = [p for p in pairs.values() if _has_pursuer(next(iter(p.values()))["params"]) == want]
        out[name] = {"encounters": len(rows)} | {c: sum(p[c]["nmac"] for p in rows) for c in controllers}
    return out


def _has_pursuer(params: dict) -> bool:
    return any(params.get(f"i{j}_behavior") == "pursuit" for j in range(1, params["intruders"] + 1))


def _cost(pairs: dict[int, dict[str, dict]], controllers: tuple[str, ...]) -> dict:
    """What avoiding cost, per controller, over the encounters no controller had an NMAC in: the mean
    goal deviation, and the median time to goal of the transits that reached it (with how many did)."""
    clean = [p for p in pairs.values() if not any(r["nmac"] for r in p.values())]
    out = {"encounters": len(clean)}
    for c in controllers:
        dev = [p[c]["mean_goal_deviation_m"] for p in clean if p[c]["mean_goal_deviation_m"] is not None]
        transits = [p[c] for p in clean if p[c]["params"]["task"] == "transit"]
        times = [r["time_to_goal_s"] for r in transits if r["time_to_goal_s"] is not None]
        out[c] = {"mean_goal_deviation_m": float(np.mean(dev)) if dev else None,
                  "time_to_goal_s_median": float(np.median(times)) if times else None,
                  "transits_reaching_goal": [len(times), len(transits)]}
    return out


def by_parameter(records: list[dict], controllers: tuple[str, ...], bins: int = 4) -> list[dict]:
    """Per sampled parameter (the encounter's, and its first intruder's), per bin (quartiles of a
    number, or each value): encounters and each controller's NMACs."""
    pairs = paired(records, controllers)
    if not pairs:
        return []
    a = controllers[0]
    names = sorted({k for p in pairs.values() for k in p[a]["params"]
                    if not (k[0] == "i" and k[1:2].isdigit() and not k.startswith("i1_"))})  # the first intruder's
    out = []
    for name in names:
        values = [p[a]["params"].get(name) for p in pairs.values()]
        known = [v for v in values if v is not None]
        if len(set(map(str, known))) <= 1:
            continue  # constant: nothing to bin
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in known) and len(set(known)) > bins:
            edges = np.quantile(np.array(known, float), np.linspace(0, 1, bins + 1))
            labels = [f"[{edges[i]:.3g}, {edges[i + 1]:.3g}{']' if i == bins - 1 else ')'}" for i in range(bins)]

            def bin_of(v, edges=edges):
                return None if v is None else min(int(np.searchsorted(edges, v, side="right")) - 1, bins - 1)
        else:
            labels = sorted({str(v) for v in known})

            def bin_of(v, labels=labels):
                return None if v is None else labels.index(str(v))
        for i, label in enumerate(labels):
            sel = [p for p, v in zip(pairs.values(), values, strict=True) if bin_of(v) == i]
            out.append({"parameter": name, "bin": label, "n": len(sel)}
                       | {f"nmac_{c}": sum(p[c]["nmac"] for p in sel) for c in controllers})
    return out


def worst(records: list[dict], controller: str = "cmpc", count: int = WORST) -> list[dict]:
    """The ``controller``'s encounters that came closest (NMACs first, then by clearance)."""
    rows = [r for r in records if r["controller"] == controller and r["min_clearance_m"] is not None]
    return sorted(rows, key=lambda r: (not r["nmac"], r["min_clearance_m"]))[:count]


def write(out: Path, records: list[dict], controllers: tuple[str, ...], campaign: dict, elapsed_s: float | None,
          command: str) -> Path:
    """summary.json, report.md and miss_cdf.png into ``out``."""
    summary = summarize(records, controllers)
    summary["campaign"] = campaign | ({"elapsed_s": elapsed_s} if elapsed_s is not None else {})
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    cdf = _cdf_png(out / "miss_cdf.png", records, controllers)
    bins = by_parameter(records, controllers)
    lines = [f"# Encounter campaign: {summary['encounters']} encounters x {', '.join(controllers)}", "",
             f"Made by {command} (model `{campaign['model_file']}`, seed {campaign['seed']}, contingency "
             f"`{campaign['contingency']}`" + (f", surveillance profile `{campaign['surveillance']['name']}` in place "
                                               "of the model's" if campaign.get("surveillance") else "") + ")"
             + (f"; {duration_text(elapsed_s)} of flying." if elapsed_s else "."), "",
             f"NMAC: centre distance below the two radii summed. LoWC (loss of well clear): closer than the "
             f"radii summed plus {WELL_CLEAR_MARGIN_M:g} m (the controllers' default margin, as a centre distance). "
             "Intervals: "
             "95 %, Wilson for rates, a paired bootstrap over encounters for risk ratios.", "",
             "| controller | encounters | NMAC | P(NMAC) [95 %] | LoWC | P(LoWC) [95 %] | encounters per core-hour |",
             "|---|---|---|---|---|---|---|"]
    for c, s in summary["controllers"].items():
        rate = summary["encounters_per_core_hour"][c]
        lines.append(f"| {c} | {s['n']} | {s['nmac']} | {_p(s['p_nmac'], s['p_nmac_ci95'])} | {s['lowc']} | "
                     f"{_p(s['p_lowc'], s['p_lowc_ci95'])} | {'-' if rate is None else f'{rate:,.0f}'} |")
    lines += ["", "## Risk ratios", "", "| ratio | NMAC [95 %] | LoWC [95 %] |", "|---|---|---|"]
    for name, r in summary["risk_ratios"].items():
        lines.append(f"| {name} | {_ratio(r['nmac'], r['nmac_ci95'])} | {_ratio(r['lowc'], r['lowc_ci95'])} |")
    if summary["risk_ratios_oracle_avoided"]:
        lines += ["", f"### Over the {summary['oracle_avoided']} encounters the oracle avoids", "",
                  "| ratio | NMAC [95 %] | LoWC [95 %] |", "|---|---|---|"]
        for name, r in summary["risk_ratios_oracle_avoided"].items():
            lines.append(f"| {name} | {_ratio(r['nmac'], r['nmac_ci95'])} | {_ratio(r['lowc'], r['lowc_ci95'])} |")
    lines += [f"* {n}" for n in summary["notes"]]
    pursued = summary["pursued"]
    lines += ["", "## Pursuers", "", "| controller | NMAC with a pursuer | NMAC without |", "|---|---|---|"]
    lines += [f"| {c} | {pursued['with_pursuer'][c]} of {pursued['with_pursuer']['encounters']} | "
              f"{pursued['without_pursuer'][c]} of {pursued['without_pursuer']['encounters']} |" for c in controllers]
    if summary["discordant"]:
        lines += ["", "## Encounter by encounter: an NMAC under one side of a ratio only", "",
                  "| a/b | NMAC under a only | under b only | where a only: closest approach, median m, a / b |",
                  "|---|---|---|---|"]
        for d in summary["discordant"]:
            closest = d["closest_m_median_where_only_a"]
            lines.append(f"| {d['a']}/{d['b']} | {d['only_a']} | {d['only_b']} | "
                         f"{_number(closest['a'])} / {_number(closest['b'])} |")
    if summary["acted"]:
        lines += ["", "## How often the autopilots' own avoidance acted", "",
                  "| controller | encounters it acted in |", "|---|---|"]
        lines += [f"| {c} | {n} of {summary['encounters']} |" for c, n in summary["acted"].items()]
    cost = summary["cost"]
    lines += ["", f"## What avoiding costs (the {cost['encounters']} encounters without an NMAC for any controller)",
              "", "| controller | mean goal deviation m | median time to goal s | transits reaching the goal |",
              "|---|---|---|---|"]
    for c in controllers:
        reached, transits = cost[c]["transits_reaching_goal"]
        lines.append(f"| {c} | {_number(cost[c]['mean_goal_deviation_m'])} | "
                     f"{_number(cost[c]['time_to_goal_s_median'])} | {reached} of {transits} |")
    if cdf:
        lines += ["", "## Miss distances", "", "![miss distance CDF](miss_cdf.png)", "",
                  "The closest centre distance of each encounter, per controller (the NMAC line at the radii "
                  "summed)."]
    if bins:
        lines += ["", "## Where each fails: NMACs per bin of each sampled parameter", "",
                  "| parameter | bin | encounters | " + " | ".join(controllers) + " |",
                  "|---|---|---|" + "---|" * len(controllers)]
        for b in bins:
            lines.append(f"| {b['parameter']} | {b['bin']} | {b['n']} | "
                         + " | ".join(str(b[f"nmac_{c}"]) for c in controllers) + " |")
    focus = "cmpc" if "cmpc" in controllers else controllers[-1]
    avoidable = oracle_avoided(records)
    tables = [(f"## The closest encounters of `{focus}`", worst(records, focus))]
    if focus == "cmpc" and "mpc" in controllers:  # its own failures: the NMACs the MPC does not have
        passed = {r["encounter"] for r in records if r["controller"] == "mpc" and not r["nmac"]}
        tables.append(("## The closest encounters of `cmpc` that `mpc` passes without an NMAC",
                       worst([r for r in records if r["encounter"] in passed], focus)))
    for title, bad in tables:
        if not bad:
            continue
        lines += ["", title, "",
                  "| encounter | NMAC | min separation m | clearance m | intruders | task | oracle | replay |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['encounter']} | {'**yes**' if r['nmac'] else 'no'} | {r['min_separation_m']:.3f} | "
                  f"{r['min_clearance_m']:+.3f} | {r['params']['intruders']} | {r['params']['task']} | "
                  f"{_oracle(avoidable.get(r['encounter']))} | `cmpc campaign replay {out} {r['encounter']}` |"
                  for r in bad]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return out / "report.md"


def _oracle(avoided: bool | None) -> str:
    return "-" if avoided is None else "avoids" if avoided else "NMAC"


def _cdf_png(path: Path, records: list[dict], controllers: tuple[str, ...]) -> bool:
    """The miss-distance CDFs: every controller over its whole range, and near the NMAC line (where
    the offboard controllers part); ten colours, solid, then dashed, dotted, dash-dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = []
    for c in controllers:
        seps = np.sort([r["min_separation_m"] for r in records if r["controller"] == c and
                        r["min_separation_m"] is not None])
        if seps.size:
            curves.append((c, seps))
    if not curves:
        return False
    radii = [r["min_separation_m"] - r["min_clearance_m"] for r in records if r["min_clearance_m"] is not None]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), dpi=110)
    for ax, right in zip(axes, (None, 2.5 * min(radii) if radii else 1.5), strict=True):
        for i, (c, seps) in enumerate(curves):
            ax.step(seps, np.arange(1, seps.size + 1) / seps.size, where="post", label=c, color=f"C{i % 10}",
                    ls=("-", "--", ":", "-.")[i // 10 % 4])
        if radii:
            ax.axvline(min(radii), color="k", ls=":", lw=1.0, label="NMAC")
        ax.set_xlabel("closest centre distance (m)")
        ax.set_xlim(0, right)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of encounters")
    axes[1].set_title("near the NMAC line", fontsize=9)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _number(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _p(p, ci) -> str:
    return "-" if p is None else f"{p:.4f} [{ci[0]:.4f}, {ci[1]:.4f}]"


def _ratio(r, ci) -> str:
    if r is None:
        return "undefined"
    return f"{r:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"


__all__ = ["wilson", "risk_ratio", "summarize", "by_parameter", "worst", "write", "oracle_avoided", "ratios_of"]
