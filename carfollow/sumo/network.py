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


#: The two edges of :func:`ring_road`'s first ring, in driving order.
RING_EDGES = ("ring0", "ring1")


def ring_edges(r: int) -> tuple[str, str]:
    """The two edges of ring ``r`` of :func:`ring_road`, in driving order (ring 0: :data:`RING_EDGES`)."""
    return RING_EDGES if r == 0 else (f"{RING_EDGES[0]}_{r}", f"{RING_EDGES[1]}_{r}")


def ring_road(folder: str | Path, length_m: float, rings: int = 1) -> Path:
    """``rings`` separate one-lane circles of circumference ``length_m`` side by side: ring r has the
    edges :func:`ring_edges` ``(r)``, half the circle each."""
    if not length_m > 0 or rings < 1:
        raise ValueError(f"ring length must be positive and rings >= 1, got {length_m} m, {rings}")
    radius = length_m / (2 * math.pi)

    def arc(x0: float, a0: float, a1: float, n: int = 32) -> str:
        pts = ((x0 + radius * math.sin(a0 + (a1 - a0) * k / n), radius - radius * math.cos(a0 + (a1 - a0) * k / n))
               for k in range(n + 1))
        return " ".join(f"{x:.6f},{y:.6f}" for x, y in pts)

    half = length_m / 2
    nodes, edges = [], []
    for r in range(rings):
        x0 = r * (2 * radius + 20.0)
        a, b = ring_edges(r)
        nodes.append(f'<node id="n0_{r}" x="{x0:.6f}" y="0"/><node id="n1_{r}" x="{x0:.6f}" y="{2 * radius:.6f}"/>')
        edges.append(f'<edge id="{a}" from="n0_{r}" to="n1_{r}" numLanes="1" speed="{LANE_SPEED!r}" '
                     f'length="{half!r}" shape="{arc(x0, 0, math.pi)}"/>'
                     f'<edge id="{b}" from="n1_{r}" to="n0_{r}" numLanes="1" speed="{LANE_SPEED!r}" '
                     f'length="{half!r}" shape="{arc(x0, math.pi, 2 * math.pi)}"/>')
    return _netconvert(Path(folder), "ring", f"<nodes>{''.join(nodes)}</nodes>", f"<edges>{''.join(edges)}</edges>")
