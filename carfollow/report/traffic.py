"""TRAFFIC.md: the traffic job's section of the report (beside REPORT.md), from traffic.json."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..ledger import write_atomic
from ..traffic.ring import SUGIYAMA_WAVE_KMH


def _f(x, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def _median(xs) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.median(xs)) if xs else math.nan


def string_table(models: dict) -> list[str]:
    lines = ["| model | v_e (m/s) | unstable drivers | peak gain, median | worst driver: peak gain at period (s) "
             "| linearised peak, median | pulse L2 growth, median | collisions |",
             "|---|---|---|---|---|---|---|---|"]
    for m, e in models.items():
        per = e.get("string_stability") or {}
        if not per:
            continue
        n_speeds = len(next(iter(per.values())))
        for k in range(n_speeds):
            rows = [per[d][k] for d in per]
            unstable = sum(r["verdict"] == "unstable" for r in rows)
            idle = sum(r["verdict"] == "unresponsive" for r in rows)
            peaks = [r["sweep"]["peak_gain"] for r in rows]
            worst = max(rows, key=lambda r: r["sweep"]["peak_gain"] if math.isfinite(r["sweep"]["peak_gain"]) else math.inf)
            linear = [r["linear"]["peak_gain"] for r in rows if r.get("linear")]
            lines.append(f"| {m} | {rows[0]['speed']:g} | {unstable}/{len(rows)}{f' ({idle} unresponsive)' if idle else ''} "
                         f"| {_f(_median(peaks), 5)} | "
                         f"{_f(worst['sweep']['peak_gain'], 5)} at {worst['sweep']['peak_period']:g} | "
                         f"{_f(_median(linear), 5) if linear else '-'} | {_f(_median([r['pulse']['growth'] for r in rows]), 3)} "
                         f"| {sum(r['collisions'] for r in rows)} |")
    return lines


def ring_table(models: dict) -> list[str]:
    lines = ["| model | rings with waves | formed at (s, median) | amplitude (m/s, median) | wave speed (km/h, median) "
             "| observed (Sugiyama 2008, km/h) | mean speed (m/s) | min speed (m/s) | rings with collisions |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m, e in models.items():
        rows = list((e.get("ring") or {}).values())
        if not rows:
            continue
        lines.append(f"| {m} | {sum(r['formed'] for r in rows)}/{len(rows)} | {_f(_median([r['formed_at'] for r in rows]), 0)} "
                     f"| {_f(_median([r['amplitude'] for r in rows]))} | {_f(_median([r['wave_speed_kmh'] for r in rows]), 1)} "
                     f"| {SUGIYAMA_WAVE_KMH:.0f} "
                     f"| {_f(_median([r['mean_speed'] for r in rows]))} | {_f(min(r['min_speed'] for r in rows))} "
                     f"| {sum(r['collisions'] > 0 for r in rows)}/{len(rows)} |")
    return lines


def mix_table(mix: dict) -> list[str]:
    summary = mix["summary"]
    densities = sorted({r["density"] for r in summary})
    lines = ["| aggressive share | " + " | ".join(f"q at {d:g} veh/km" for d in densities)
             + " | rings with waves | wave speed (km/h) | collisions |",
             "|---|" + "---|" * (len(densities) + 3)]
    for share in sorted({r["share"] for r in summary}):
        g = {r["density"]: r for r in summary if r["share"] == share}
        waves = [r["wave_speed_kmh"] for r in g.values() if r["waves"]]
        lines.append(f"| {100 * share:.0f}% | " + " | ".join(f"{g[d]['flow']:.0f}" for d in densities)
                     + f" | {sum(r['waves'] for r in g.values())}/{sum(r['rings'] for r in g.values())}"
                     + f" | {_f(_median(waves), 1)} | {sum(r['collisions'] for r in g.values())} |")
    return lines


def platoon_table(platoon: dict) -> list[str]:
    lines = ["| model | platoons x vehicles | spacing RMSPE closed loop | open loop | speed RMSPE closed loop | open loop "
             "| collisions closed / open |", "|---|---|---|---|---|---|---|"]
    for m, r in platoon["models"].items():
        def pooled(kind, metric, r=r):
            return _median([v[metric] for v in r[kind].values()])
        cc = sum(v["collisions"] for v in r["closed"].values())
        oc = sum(v["collisions"] for v in r["open"].values())
        lines.append(f"| {m} | {r['platoons']} x {r['vehicles']} | {_f(pooled('closed', 'spacing_rmspe'), 3)} "
                     f"| {_f(pooled('open', 'spacing_rmspe'), 3)} | {_f(pooled('closed', 'speed_rmspe'), 3)} "
                     f"| {_f(pooled('open', 'speed_rmspe'), 3)} | {cc} / {oc} |")
    return lines


def real_platoon_table(real: dict) -> list[str]:
    lines = ["| model | position | chains | spacing RMSE closed loop (m) | open loop (m) | spacing RMSPE closed | open "
             "| speed RMSPE closed | open | collisions closed / open |", "|---|---|---|---|---|---|---|---|---|---|"]
    for m, r in real["models"].items():
        for k, row in r["by_position"].items():
            c, o = row["closed"], row["open"]
            lines.append(f"| {m} | {k} | {row['chains']} | {_f(c['spacing_rmse'])} | {_f(o['spacing_rmse'])} "
                         f"| {_f(c['spacing_rmspe'], 3)} | {_f(o['spacing_rmspe'], 3)} | {_f(c['speed_rmspe'], 3)} "
                         f"| {_f(o['speed_rmspe'], 3)} | {c['collisions']} / {o['collisions']} |")
    return lines


def write_traffic_report(res: dict, out: Path) -> Path:
    cfg = res["config"]
    ss, rc, mc = cfg["string_stability"], cfg["ring"], cfg["mix"]
    models = res["models"]
    lines = ["# Learned drivers in traffic", "",
             f"Profile: {res.get('profile') or '-'}. Every number comes from the package's closed-loop simulator "
             "(`carfollow.sim.chain`, the paper's Eq. 3 for every vehicle); formulas and sources in docs/traffic.md. "
             f"Wall time {res['timings']['total']:.0f} s.", "",
             "## String stability", "",
             f"Frequency sweep: one follower of a driver's model at its equilibrium gap; after {ss['warmup']:g} s the "
             f"leader oscillates by {ss['sine_amplitude']:g} m/s with each of {ss['band_points']} log-spaced periods "
             f"from {ss['band'][0]:g} to {ss['band'][1]:g} s; after {ss['settle']:g} s more, the gain is the follower's "
             "speed amplitude over the leader's at that frequency (the car-to-car transfer function). Unstable when the "
             f"peak gain over the band exceeds 1 + {ss['tolerance']:g} or a vehicle collides (unresponsive: no collision, "
             "peak gain below 0.01, the follower ignores its leader). Linearised peak: the exact "
             "transfer function of the model's linearised update on a dense grid (the check; '-' for recurrent models). "
             f"Pulse: {ss['n_vehicles']} followers, the leader brakes at {ss['pulse_decel']:g} m/s^2 for "
             f"{ss['pulse_seconds']:g} s and back; growth = geometric mean of the L2-norm ratio per vehicle (reported, "
             "not the verdict). One row per model and equilibrium speed, over its drivers.", ""]
    lines += string_table(models)
    lines += ["", "## Stop-and-go waves on the ring", "",
              f"{rc['vehicles']} vehicles of one driver's model ({rc['vehicle_length']:g} m long) on a {rc['length']:g} m "
              f"circuit (Sugiyama et al. 2008), started uniform at the median equilibrium speed with vehicle 0 "
              f"{rc['kick']:g} m ahead of its slot; {rc['duration']:g} s, measures after {rc['transient']:g} s. Waves: "
              f"speed standard deviation above {rc['threshold']:g} m/s. One ring per driver. Sugiyama et al. (2008) observed "
              f"their jam travelling upstream at about {SUGIYAMA_WAVE_KMH:.0f} km/h; the models' wave speeds are beside "
              "it (a wave speed is the ground speed of the stop-and-go pattern, negative: upstream).", ""]
    lines += ring_table(models)
    lines += [""]
    for m in models:
        p = out / "figures" / f"traffic_ring_{m}.png"
        if p.exists():
            lines += [f"![time-space diagram, {m}](figures/{p.name})", ""]
    if res.get("mix"):
        mix = res["mix"]
        n_a = sum(s == "aggressive" for s in mix["styles"].values())
        lines += ["## Traffic mix of driver archetypes", "",
                  f"Rings of {rc['vehicles']} {mix['model']} vehicles, each drawn from the calibrated drivers: aggressive "
                  f"(k-means style; {n_a} of {len(mix['styles'])} drivers) with probability = share, else conservative; "
                  f"{mc['draws']} rings per share and density. Flow q = density x mean speed (veh/h) after the transient.", ""]
        lines += mix_table(mix)
        lines += ["", "![fundamental diagram](figures/traffic_fundamental.png)", ""]
    if res.get("platoon") and res["platoon"]["models"]:
        pl = res["platoon"]
        lines += ["## Platoon replay against observation", "",
                  f"{pl['split']} platoons of `{pl['path']}`: the observed first car is replayed, every follower is its "
                  "driver's model behind the simulated car ahead (closed loop), scored against its own observed "
                  "trajectory; open loop = the same followers behind their observed leaders. Median over drivers of the "
                  "pooled RMSPE (Eq. 5/6).", ""]
        lines += platoon_table(pl)
        lines += [""]
    real = res.get("real_platoons")
    if real:
        lines += ["## Real platoons: NGSIM I-80 chains", ""]
        if real.get("skipped"):
            lines += [f"Skipped: {real['skipped']}.", ""]
        else:
            first = next(iter(real["models"].values()), {})
            lines += [f"The I-80 pairs of `{real['path']}` that chain (a pair's leader is another pair's follower, same "
                      f"NGSIM file, overlapping times): {real['chains']} chains, with "
                      f"{', '.join(str(k) for k in real['followers'])} followers behind their first car, over "
                      f"{', '.join(f'{s:g}' for s in real['seconds'])} s (the window all pairs of a chain cover). The "
                      "observed first car is replayed; every follower is simulated behind the simulated car ahead "
                      "(closed loop) and compared with the observed follower at its position (1 = right behind the "
                      f"first car); open loop = behind its observed leader. Drivers: {first.get('mode', '-')} "
                      "(median over the model's drivers).", ""]
            lines += real_platoon_table(real)
            lines += [""]
    path = out / "TRAFFIC.md"
    write_atomic(path, "\n".join(lines) + "\n")
    return path
