"""How far SUMO's trajectories are from the package simulator's (docs/sumo.md quotes this output).

Synthetic replayed leaders (one braking to a stop), SUMO's own IDM from an exported vType, and
package policies (freshly initialised NNa / NNaRT / RNN networks, the IDM) driving SUMO vehicles
through libsumo; then SUMO's IDM on the 22-vehicle, 230 m ring for 600 s against the package's ring,
in calm traffic and with stop-and-go waves, where SUMO also brakes for the next edge's rearmost
vehicle (carfollow/sumo/next_edge.py): the ring with that rule added is printed beside.
Prints the largest speed and spacing differences in float64. Needs `make setup-sumo`.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from carfollow.models import load_policy  # noqa: E402
from carfollow.models.idm import PARAM_NAMES, IDMPolicy  # noqa: E402
from carfollow.sim.simulator import simulate  # noqa: E402
from carfollow.sumo import sumo_ring_idm  # noqa: E402
from carfollow.sumo.next_edge import ring_agreement  # noqa: E402
from carfollow.sumo.replay import replay  # noqa: E402
from tests.test_sumo import AGGRESSIVE, CONSERVATIVE, WAVES, _nna_checkpoint, _rnn_checkpoint, periods  # noqa: E402


def diff(sumo: dict, roll) -> tuple[float, float]:
    return (float(np.abs(sumo["speed"] - roll.speed[0].numpy()).max()),
            float(np.abs(sumo["spacing"] - roll.spacing[0].numpy()).max()))


def main() -> None:
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        # pyarrow 26 in use in the same process as libsumo (built against Arrow 23): no conflict
        pq.write_table(pa.table({"x": [1.0, 2.0]}), Path(tmp) / "t.parquet")
        assert pq.read_table(Path(tmp) / "t.parquet").num_rows == 2
        batch = periods(n=6, T=600)
        stopped = int((batch.v_leader == 0).sum())
        print(f"replayed leaders: {batch.v_leader.shape[0]} periods x {batch.v_leader.shape[1]} steps, "
              f"{stopped} leader samples at standstill")
        for name, params in (("aggressive", AGGRESSIVE), ("conservative", CONSERVATIVE)):
            pol = IDMPolicy(torch.tensor([[params[k] for k in PARAM_NAMES]], dtype=torch.float64))
            roll = simulate(pol, batch)
            t0 = time.perf_counter()
            dv, ds = diff(replay(batch, idm_params=params), roll)
            stop = int((roll.speed == 0).sum())
            print(f"  SUMO IDM vType {name:12s}: max |speed diff| {dv:.2e} m/s, max |spacing diff| {ds:.2e} m "
                  f"({stop} follower samples at 0 m/s; {time.perf_counter() - t0:.1f} s)")
        calm = periods(seed=5, n=6, T=300, stop=False, gap=40.0)
        ckpts = {"nna": _nna_checkpoint(Path(tmp) / "nna.pt", 1, 1), "nna_rt": _nna_checkpoint(Path(tmp) / "rt.pt", 10, 2),
                 "rnn": _rnn_checkpoint(Path(tmp) / "rnn.pt", 3)}
        for name, path in ckpts.items():
            policy = load_policy(path)
            dv, ds = diff(replay(calm, policy=policy), simulate(policy, calm))
            print(f"  libsumo-driven {name:14s}: max |speed diff| {dv:.2e} m/s, max |spacing diff| {ds:.2e} m")
        pol = IDMPolicy(torch.tensor([[AGGRESSIVE[k] for k in PARAM_NAMES]], dtype=torch.float64))
        dv, ds = diff(replay(batch, policy=pol), simulate(pol, batch))
        print(f"  libsumo-driven {'idm (policy)':14s}: max |speed diff| {dv:.2e} m/s, max |spacing diff| {ds:.2e} m")

    n, L = 22, 230.0
    for label, params in (("calm (aggressive set)", AGGRESSIVE), ("waves (30, 1.0, 0.5, 1.5, 4, 2)", WAVES)):
        out = sumo_ring_idm(n, L, 600.0, 0.1, {**params, "perturbation": 2.0})
        agree = ring_agreement(out, params, L)
        laps = (out["position"][-1] - out["position"][0]) / L
        print(f"ring {n} vehicles, {L:g} m, 600 s, {label}: speed std over the last 60 s {agree['speed_std']:.2f} m/s, "
              f"laps {laps.min():.1f}-{laps.max():.1f}, samples at 0 m/s {int((out['speed'] == 0).sum())}")
        for name, text in (("package", "package ring (simulate_ring)"),
                           ("next_edge_leaders", "package ring + SUMO's next-edge leaders")):
            r = agree[name]
            first = "never" if r["first_time"] is None else f"from t = {r['first_time']:.1f} s"
            extra = f"; next-edge leader binding {r['binding']} times" if "binding" in r else ""
            print(f"  vs {text:40s}: max |position diff| {r['position']:.2e} m, |gap diff| {r['gap']:.2e} m, "
                  f"|speed diff| {r['speed']:.2e} m/s; above 1e-9 m {first}{extra}")
        print(f"  SUMO ring: {out['vehicle_steps']} vehicle-steps in {out['seconds']:.2f} s with the reads "
              f"({out['vehicle_steps'] / out['seconds']:.0f}/s; simulationStep alone {out['step_seconds']:.2f} s, "
              f"{out['vehicle_steps'] / out['step_seconds']:.0f}/s)")

if __name__ == "__main__":
    main()
