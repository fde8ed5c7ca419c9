"""SUMO road networks for the package's two set-ups, built by netconvert from plain XML.

A straight single-lane road (a replayed leader and its followers) and a single-lane ring (a
circle of two half-circle edges). Edge lengths are given explicitly and internal junction lanes
are switched off, so the lane lengths are exactly the asked lengths and a ring's circuit is
exactly ``length_m`` (netconvert would otherwise shorten the edges by the junction shapes).
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

from .session import sumo_binary

#: Lane speed limit (m/s) of the generated roads: far above any driver's v0, so that SUMO's desired
#: speed ``min(maxSpeed, desiredMaxSpeed, limit)`` is the driver's own v0.
LANE_SPEED = 100.0


def _netconvert(folder: Path, name: str, nodes: str, edges: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.nod.xml").write_text(nodes)
    (folder / f"{name}.edg.xml").write_text(edges)
    net = folder / f"{name}.net.xml"
    cmd = [sumo_binary("netconvert"), "--node-files", str(folder / f"{name}.nod.xml"),
           "--edge-files", str(folder / f"{name}.edg.xml"), "--output-file", str(net),
           "--no-internal-links", "true", "--no-turnarounds", "true", "--precision", "6",
           "--no-warnings", "true"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"netconvert failed building {net}:\n{done.stderr or done.stdout}")
    return net


def straight_road(folder: str | Path, length_m: float, n_roads: int = 1) -> Path:
    """``n_roads`` parallel straight one-lane roads ``length_m`` long, edges ``road0``, ``road1``, ...
    (unconnected: one replayed leader per road); returns the .net.xml."""
    if not length_m > 0 or n_roads < 1:
        raise ValueError(f"need a positive length and at least one road, got {length_m} m, {n_roads}")
    nodes = "".join(f'<node id="s{i}" x="0" y="{20.0 * i!r}"/><node id="e{i}" x="{length_m!r}" y="{20.0 * i!r}"/>'
                    for i in range(n_roads))
    edges = "".join(f'<edge id="{road_edge(i)}" from="s{i}" to="e{i}" numLanes="1" speed="{LANE_SPEED!r}" '
                    f'length="{length_m!r}"/>' for i in range(n_roads))
    return _netconvert(Path(folder), "straight", f"<nodes>{nodes}</nodes>", f"<edges>{edges}</edges>")


def road_edge(i: int) -> str:
    """Edge id of the i-th road of :func:`straight_road`."""
    return f"road{i}"


#: The two edges of :func:`ring_road`, in driving order.
RING_EDGES = ("ring0", "ring1")


def ring_road(folder: str | Path, length_m: float) -> Path:
    """A one-lane circle of circumference ``length_m``: edges ``ring0`` then ``ring1``, half each."""
    if not length_m > 0:
        raise ValueError(f"ring length must be positive, got {length_m}")
    radius = length_m / (2 * math.pi)

    def arc(a0: float, a1: float, n: int = 32) -> str:
        pts = ((radius * math.sin(a0 + (a1 - a0) * k / n), radius - radius * math.cos(a0 + (a1 - a0) * k / n))
               for k in range(n + 1))
        return " ".join(f"{x:.6f},{y:.6f}" for x, y in pts)

    half = length_m / 2
    nodes = f'<nodes><node id="n0" x="0" y="0"/><node id="n1" x="0" y="{2 * radius:.6f}"/></nodes>'
    edges = ("<edges>"
             f'<edge id="{RING_EDGES[0]}" from="n0" to="n1" numLanes="1" speed="{LANE_SPEED!r}" '
             f'length="{half!r}" shape="{arc(0, math.pi)}"/>'
             f'<edge id="{RING_EDGES[1]}" from="n1" to="n0" numLanes="1" speed="{LANE_SPEED!r}" '
             f'length="{half!r}" shape="{arc(math.pi, 2 * math.pi)}"/>'
             "</edges>")
    return _netconvert(Path(folder), "ring", nodes, edges)
