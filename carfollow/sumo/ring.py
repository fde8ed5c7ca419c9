"""SUMO's own IDM on a ring road: the reference the traffic benchmark times the package against.

``n`` vehicles on a one-lane circle of ``length_m`` (:func:`~carfollow.sumo.network.ring_road`),
vehicle 0 in front, vehicle i right behind vehicle i-1 and vehicle 0 following vehicle n-1 (the
package's ring order). Their routes repeat the circle's two edges often enough for the duration
at SUMO's speed cap, so they circulate for the whole run; teleporting of stuck vehicles is off.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from ..models.idm_law import PARAM_NAMES
from .network import ring_edges, ring_road
from .session import simulation
from .vtypes import LENGTH, SPEED_CAP, params_dict, write_vtypes

#: Optional keys of ``params`` beside the IDM parameters (:data:`~carfollow.models.idm.PARAM_NAMES`).
OPTIONS = {
    "length": "vehicle length, m (default 5)",
    "initial_speed": "every vehicle's speed at t = 0, m/s (default the IDM equilibrium speed of the uniform gap)",
    "perturbation": "vehicle 0 starts this many metres behind its uniform place (default 0)",
    "max_deceleration": "braking bound, m/s^2 (SUMO's emergencyDecel; default 9, the package's guard)",
}


def equilibrium_speed(params: dict, gap: float) -> float:
    """The IDM's steady speed at net gap ``gap``: the root of Eq. 1 with dv = 0 (0 if gap <= s0)."""
    from scipy.optimize import brentq

    p = params_dict(params)
    if gap <= p["s0"]:
        return 0.0
    f = lambda v: 1.0 - (v / p["v0"]) ** p["beta"] - ((p["s0"] + v * p["T"]) / gap) ** 2
    return float(brentq(f, 0.0, p["v0"], xtol=1e-12))


def sumo_ring_idm(n_vehicles: int, length_m: float, duration_s: float, dt: float, params: dict,
                  rings: int = 1) -> dict:
    """Run SUMO's IDM (ballistic update, one IDM step per step) on ``rings`` identical rings in one
    simulation; trajectories and timing.

    ``params``: the package's IDM parameters by name (v0, T, a_max, b_comf, beta, s0) and any of
    :data:`OPTIONS`. Returns ``seconds`` (wall time of the whole stepping loop, reads included),
    ``step_seconds`` / ``step_cpu_seconds`` (wall and process CPU time of ``simulationStep`` alone:
    SUMO's own time), ``read_seconds`` / ``read_cpu_seconds`` (the two libsumo reads per vehicle
    and step), ``vehicle_steps`` (rings x n x steps), ``speed``, ``position`` (unwrapped arc
    position, m: vehicle i starts at ``-i length_m / n``; modulo ``length_m`` it is the place on the
    circle) and ``gap`` (net gap to the vehicle ahead), each ``(steps + 1, n)`` from t = 0 for one
    ring, ``(steps + 1, rings, n)`` for several, and ``time`` ``(steps + 1,)``.
    """
    unknown = set(params) - set(PARAM_NAMES) - set(OPTIONS)
    if unknown:
        raise ValueError(f"unknown ring parameter(s) {sorted(unknown)}: use {PARAM_NAMES} and {sorted(OPTIONS)}")
    idm = params_dict({k: params[k] for k in PARAM_NAMES if k in params})
    n, R = int(n_vehicles), int(rings)
    length = float(params.get("length", LENGTH))
    spacing = length_m / max(n, 1)
    if n < 1 or spacing <= length:
        raise ValueError(f"{n} vehicles of {length} m do not fit on a {length_m} m ring")
    if R < 1:
        raise ValueError(f"rings must be >= 1, got {rings}")
    steps = int(round(duration_s / dt))
    if steps < 1:
        raise ValueError(f"duration {duration_s} s is shorter than one step of {dt} s")
    v_init = float(params.get("initial_speed", equilibrium_speed(idm, spacing - length)))
    if not 0 <= v_init <= idm["v0"]:
        raise ValueError(f"initial_speed {v_init} m/s must lie in [0, v0 = {idm['v0']}]: SUMO's IDM caps speeds at v0")
    shift = float(params.get("perturbation", 0.0))
    start = np.array([-i * spacing - (shift if i == 0 else 0.0) for i in range(n)])  # unwrapped
    repeats = math.ceil(duration_s * SPEED_CAP / length_m) + 2
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        net = ring_road(folder, length_m, R)
        types = write_vtypes(folder / "vtypes.xml", {"idm": idm}, dt, float(params.get("max_deceleration", 9.0)),
                             length=length)
        half = length_m / 2
        lines = ["<routes>"]
        ids = []
        for r in range(R):
            e0, e1 = ring_edges(r)
            lines += [f'  <route id="from0_{r}" edges="{e0} {e1}" repeat="{repeats}"/>',
                      f'  <route id="from1_{r}" edges="{e1} {e0}" repeat="{repeats}"/>']
            for i, x in enumerate(start % length_m):
                on1 = x >= half
                vid = f"v{i}" if R == 1 else f"r{r}v{i}"
                ids.append(vid)
                lines.append(f'  <vehicle id="{vid}" type="idm" route="{"from1" if on1 else "from0"}_{r}" depart="0" '
                             f'departPos="{float(x - half if on1 else x)!r}" departSpeed="{v_init!r}" '
                             'insertionChecks="none"/>')
        lines.append("</routes>")
        routes = folder / "ring.rou.xml"
        routes.write_text("\n".join(lines) + "\n")
        speed = np.empty((steps + 1, R * n))
        distance = np.empty((steps + 1, R * n))
        with simulation(net, routes, [types], dt, extra=["--time-to-teleport", "-1", "--no-warnings", "true"]) as ls:
            ls.simulationStep()  # insertion: the state at t = 0
            present = set(ls.vehicle.getIDList())
            if present != set(ids):
                raise RuntimeError(f"SUMO inserted {len(present)} of {R * n} ring vehicles")
            get_speed, get_distance, step = ls.vehicle.getSpeed, ls.vehicle.getDistance, ls.simulationStep
            clock, cpu = time.perf_counter, time.process_time
            in_step = in_step_cpu = in_read = in_read_cpu = 0.0
            t0 = clock()
            for k in range(steps + 1):
                s, c = clock(), cpu()
                for i, v in enumerate(ids):
                    speed[k, i] = get_speed(v)
                    distance[k, i] = get_distance(v)
                s2, c2 = clock(), cpu()
                in_read += s2 - s
                in_read_cpu += c2 - c
                if k < steps:
                    step()
                    in_step += clock() - s2
                    in_step_cpu += cpu() - c2
            seconds = clock() - t0
    # getDistance is SUMO's odometer, counted from the insertion
    position = np.tile(start, R)[None, :] + (distance - distance[0])
    position = position.reshape(steps + 1, R, n)
    ahead = np.roll(position, 1, axis=2)  # vehicle i follows vehicle i-1; vehicle 0 follows n-1
    ahead[..., 0] += length_m
    gap = ahead - position - length
    speed = speed.reshape(steps + 1, R, n)
    if R == 1:
        position, gap, speed = position[:, 0], gap[:, 0], speed[:, 0]
    return {"seconds": seconds, "step_seconds": in_step, "step_cpu_seconds": in_step_cpu, "read_seconds": in_read,
            "read_cpu_seconds": in_read_cpu, "vehicle_steps": R * n * steps, "rings": R, "speed": speed,
            "position": position, "gap": gap, "time": np.arange(steps + 1) * dt, "initial_speed": v_init,
            "length": length}
