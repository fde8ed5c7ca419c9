"""How far SUMO's trajectories are from the package simulator's (docs/sumo.md quotes this output).

Synthetic replayed leaders (one braking to a stop), SUMO's own IDM from an exported vType, and
package policies (freshly initialised NNa / NNaRT / RNN networks, the IDM) driving SUMO vehicles
through libsumo; then SUMO's IDM on the 22-vehicle, 230 m ring against the package's Eq. 1-3.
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

from carfollow.models.checkpoint import load_policy  # noqa: E402
from carfollow.models.idm import PARAM_NAMES, IDMPolicy  # noqa: E402
from carfollow.sim.simulator import kinematic_step, simulate  # noqa: E402
from carfollow.sumo import sumo_ring_idm  # noqa: E402
from carfollow.sumo.replay import replay  # noqa: E402
from tests.test_sumo import AGGRESSIVE, CONSERVATIVE, _nna_checkpoint, _rnn_checkpoint, periods  # noqa: E402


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

    n, L, steps = 22, 230.0, 6000
    out = sumo_ring_idm(n, L, steps * 0.1, 0.1, {**AGGRESSIVE, "perturbation": 2.0})
    v = torch.as_tensor(out["speed"][0]).reshape(1, n)
    S = torch.as_tensor(out["gap"][0]).reshape(1, n)
    dv_ = torch.roll(v, 1, dims=1) - v
    worst_v = worst_s = 0.0
    for k in range(1, steps + 1):
        acc, _ = pol.act(torch.stack([v, dv_, S], dim=-1).unsqueeze(-2), None)
        v_next = kinematic_step(v, dv_, S, v, acc)[0]
        v, dv_, S = kinematic_step(v, dv_, S, torch.roll(v_next, 1, dims=1), acc)
        worst_v = max(worst_v, float(np.abs(out["speed"][k] - v[0].numpy()).max()))
        worst_s = max(worst_s, float(np.abs(out["gap"][k] - S[0].numpy()).max()))
    print(f"ring {n} vehicles, {L} m, {steps} steps: max |speed diff| {worst_v:.2e} m/s, max |gap diff| {worst_s:.2e} m; "
          f"speed std over the last 60 s {out['speed'][-600:].std():.2f} m/s; "
          f"laps {((out['position'][-1] - out['position'][0]) / L).min():.1f}-{((out['position'][-1] - out['position'][0]) / L).max():.1f}")
    print(f"SUMO ring: {out['vehicle_steps']} vehicle-steps in {out['seconds']:.2f} s "
          f"({out['vehicle_steps'] / out['seconds']:.0f}/s; simulationStep alone {out['step_seconds']:.2f} s, "
          f"{out['vehicle_steps'] / out['step_seconds']:.0f}/s)")


if __name__ == "__main__":
    main()
