"""The package's open-loop set-up in SUMO: a replayed leader, a follower from the observed start.

Every period gets its own straight road: its leader's speed is set each step from the recorded
(or synthetic) trajectory (speed mode 0, so SUMO applies it as given), its follower is inserted at
the observed speed and gap, and is driven either by SUMO's own IDM (an exported vType) or by a
package policy through :class:`~carfollow.sumo.control.PolicyController` (all followers in one
``act`` call). The result is what :func:`carfollow.sim.simulator.simulate` computes for the same
periods, which is what the SUMO tests check.
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np

from ..data.dataset import DT, PeriodBatch
from ..sim.simulator import Policy
from .network import road_edge, straight_road
from .session import simulation
from .vtypes import LENGTH, params_dict, write_vtypes

#: Road before the follower's rear bumper at insertion and after the leader's last position (m).
MARGIN = 20.0


def replay(batch: PeriodBatch, idm_params=None, policy: Policy | None = None, dt: float = DT,
           max_deceleration: float = 9.0, folder: str | Path | None = None) -> dict[str, np.ndarray]:
    """Simulate every period of ``batch`` (``(P, T)``) in SUMO; exactly one of ``idm_params``
    (SUMO's IDM with these package parameters) or ``policy`` (a package policy through libsumo).

    ``folder``: keep the generated network, vType and route files there (an empty or new folder).
    Returns ``speed``, ``spacing`` (bumper-to-bumper gap) and ``rel_speed`` of the followers,
    ``(P, T)`` float64, NaN past each period's end; step 0 is the observed initial state.
    """
    if (idm_params is None) == (policy is None):
        raise ValueError("give exactly one of idm_params (SUMO's IDM) or policy (driven through libsumo)")
    if batch.v_leader.dim() != 2:
        raise ValueError(f"replay takes a (P, T) batch, got {tuple(batch.v_leader.shape)}")
    v_leader = batch.v_leader.double().numpy()
    v0 = batch.v_follower[:, 0].double().numpy()
    s0 = batch.spacing[:, 0].double().numpy()
    lengths = batch.lengths.numpy()
    P, T = v_leader.shape
    if (s0 <= 0).any() or (v0 < 0).any() or (v_leader < 0).any() or not np.isfinite(v_leader).all():
        raise ValueError("replay needs positive initial gaps and finite non-negative speeds")
    rear = MARGIN + LENGTH  # the follower's front bumper at insertion
    leader_start = rear + s0 + LENGTH
    travelled = np.cumsum(np.maximum(v_leader, 0.0), axis=1)[:, -1] * dt
    road = float(np.max(leader_start + travelled)) + 2 * MARGIN
    with tempfile.TemporaryDirectory() as tmp:
        if folder is not None and Path(folder).exists() and any(Path(folder).iterdir()):
            raise FileExistsError(f"{folder}: not empty; replay writes its SUMO files into an empty or new folder")
        folder = Path(folder) if folder is not None else Path(tmp)
        net = straight_road(folder, road, P)
        types = folder / "vtypes.xml"
        follower = "carfollow_idm" if idm_params is not None else "carfollow_policy"
        params = params_dict(idm_params if idm_params is not None else _carrier_params())
        write_vtypes(types, {follower: params}, dt, max_deceleration)
        routes = folder / "replay.rou.xml"
        # SUMO refuses a departure speed above the type's desired speed: such followers depart at v0
        # and get their observed speed right after the insertion (setPreviousSpeed).
        routes.write_text(_routes(P, leader_start, rear, v_leader[:, 0], np.minimum(v0, params["v0"]), follower))
        with simulation(net, routes, [types], dt, extra=["--no-warnings", "true"]) as ls:
            ls.simulationStep()  # inserts every vehicle at its departure state
            for p in np.flatnonzero(v0 > params["v0"]):
                ls.vehicle.setPreviousSpeed(f"follower{p}", float(v0[p]))
            for p in range(P):
                ls.vehicle.setSpeedMode(f"leader{p}", 0)
            controller = None
            if policy is not None:
                from .control import PolicyController

                controller = PolicyController(policy, [f"follower{p}" for p in range(P)], dt)
            out = {k: np.full((P, T), np.nan) for k in ("speed", "spacing", "rel_speed")}
            for t in range(T):
                for p in range(P):
                    if t < lengths[p]:
                        _record(ls, p, t, out)
                if t == T - 1:
                    break
                for p in range(P):
                    ls.vehicle.setSpeed(f"leader{p}", float(v_leader[p, min(t + 1, lengths[p] - 1)]))
                if controller is not None:
                    controller.step()
                ls.simulationStep()
    if idm_params is not None and np.nanmax(out["speed"]) >= params["v0"] - 1e-9:
        warnings.warn(f"a SUMO IDM follower reached its desired speed v0 = {params['v0']} m/s: SUMO caps the speed "
                      "there and brakes faster vehicles at max(b_comf, 1.5) m/s^2, unlike Eq. 1 (docs/sumo.md)",
                      SumoDeviation, stacklevel=2)
    return out


class SumoDeviation(UserWarning):
    """SUMO's IDM left the range where it equals the package's Eq. 1-3."""


def _carrier_params() -> dict:
    """A policy-driven follower's vType needs some car-following model; speed mode 0 bypasses it.
    Its v0 (60 m/s) is the highest speed SUMO lets such a vehicle drive."""
    return {"v0": 60.0, "T": 1.0, "a_max": 1.0, "b_comf": 1.5, "beta": 4.0, "s0": 2.0}


def _record(ls, p: int, t: int, out: dict) -> None:
    veh = ls.vehicle
    v, vl = veh.getSpeed(f"follower{p}"), veh.getSpeed(f"leader{p}")
    out["speed"][p, t] = v
    out["rel_speed"][p, t] = vl - v
    out["spacing"][p, t] = (veh.getLanePosition(f"leader{p}") - veh.getLength(f"leader{p}")
                            - veh.getLanePosition(f"follower{p}"))


def _routes(P: int, leader_pos, follower_pos: float, leader_speed, follower_speed, follower_type: str) -> str:
    lines = ["<routes>",
             f'  <vType id="replayed" length="{LENGTH!r}" minGap="0" maxSpeed="100" accel="100" decel="100" '
             'emergencyDecel="100" speedFactor="1" speedDev="0"/>']
    for p in range(P):
        lines.append(f'  <route id="r{p}" edges="{road_edge(p)}"/>')
    for p in range(P):
        lines.append(f'  <vehicle id="leader{p}" type="replayed" route="r{p}" depart="0" departPos="{float(leader_pos[p])!r}" '
                     f'departSpeed="{float(leader_speed[p])!r}" insertionChecks="none"/>')
        lines.append(f'  <vehicle id="follower{p}" type="{follower_type}" route="r{p}" depart="0" '
                     f'departPos="{follower_pos!r}" departSpeed="{float(follower_speed[p])!r}" insertionChecks="none"/>')
    lines.append("</routes>")
    return "\n".join(lines) + "\n"
