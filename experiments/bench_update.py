"""One DDPG update (Algorithm 1's critic, actor and target steps, K agents in lockstep) in this
working tree against a baseline git revision, side by side.

    python experiments/bench_update.py                   # against main, DDPGvRT shapes
    python experiments/bench_update.py --baseline HEAD~3 --history 1 --hidden 30   # DDPGv shapes

The baseline revision is checked out (``git worktree``) into a temporary folder. Each
measurement runs in a fresh process, one thread, subnormals flushed and freed memory kept as in
training, on one fixed replay memory (filled with seeded normal draws) and one fixed minibatch
draw: 50 warm-up updates, then ``--repeats`` blocks of 200 updates, of which the fastest block
counts (CPU time, so that other load on the machine inflates it less). The processes alternate
between the two trees ``--rounds`` times. Printed: milliseconds per update for each tree (the
median over rounds of each process's fastest block), the ratio, and whether both trees left
bitwise-identical parameters (an optimisation that does not change results must).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(history: int, hidden: int, agents: int, repeats: int) -> dict:
    """Runs in the child process, importing ``carfollow`` from the tree on ``sys.path[0]``."""
    import hashlib
    import time

    import torch

    from carfollow.models.ddpg.agent import DDPGLearner
    from carfollow.models.ddpg.buffer import Columns, ReplayBuffer
    from carfollow.models.ddpg.networks import init_table, network_shapes
    from carfollow.runtime import keep_freed_memory, set_threads

    set_threads(1)
    keep_freed_memory()
    torch.set_flush_denormal(True)
    layout = network_shapes(history, hidden, False)
    cols = Columns(3 * history, 0)
    params = init_table(layout, [torch.Generator().manual_seed(k) for k in range(agents)], 3e-3)
    learner = DDPGLearner(layout, cols, params, gamma=0.9, tau=0.01, actor_lr=1e-4, critic_lr=1e-3)
    buffer = ReplayBuffer(agents, 10_000, cols)
    g = torch.Generator().manual_seed(1)
    buffer.table.normal_(generator=g)
    buffer.table[:, :, 0] = 1.0  # the constant-1 columns the networks' bias rows read
    buffer.table[:, :, cols.action + 4] = 1.0
    buffer.table[:, :, cols.terminated] = 0.0
    buffer.size.fill_(buffer.capacity)
    mask = torch.ones(agents, dtype=torch.bool)
    uniforms = torch.rand(agents, 256, generator=g)
    for _ in range(50):
        learner.update(buffer.sample(uniforms), mask)
    best = float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        for _ in range(200):
            learner.update(buffer.sample(uniforms), mask)
        best = min(best, (time.process_time() - c0) / 200)
    return {"ms": best * 1e3, "checksum": hashlib.sha256(learner.params.numpy().tobytes()).hexdigest()}


def child(tree: Path, args) -> dict:
    code = (f"import sys; sys.path.insert(0, {str(tree)!r}); sys.path.insert(1, {str(ROOT / 'experiments')!r}); "
            "import json, bench_update; "
            f"print(json.dumps(bench_update.measure({args.history}, {args.hidden}, {args.agents}, {args.repeats})))")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env, cwd=tree)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="main", help="git revision to compare against (default main)")
    ap.add_argument("--history", type=int, default=10, help="states the actor reads (default 10: the RT variants)")
    ap.add_argument("--hidden", type=int, default=100, help="hidden units (default 100: the RT variants; DDPGv: 30)")
    ap.add_argument("--agents", type=int, default=20, help="agents in lockstep (default 20)")
    ap.add_argument("--repeats", type=int, default=8, help="blocks of 200 updates per process (default 8)")
    ap.add_argument("--rounds", type=int, default=3, help="alternations of the two trees (default 3)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-update-") as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(base), args.baseline],
                       check=True)
        try:
            runs: dict[str, list[dict]] = {"baseline": [], "this tree": []}
            for r in range(args.rounds):
                runs["baseline"].append(child(base, args))
                runs["this tree"].append(child(ROOT, args))
                print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{k} {v[-1]['ms']:.3f} ms" for k, v in runs.items()),
                      flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)
    print(f"\nK = {args.agents}, history {args.history}, {args.hidden} hidden units, minibatch 256; "
          f"baseline {args.baseline}; median over {args.rounds} rounds of the fastest of {args.repeats} x 200 updates:\n")
    med = {k: statistics.median(r["ms"] for r in v) for k, v in runs.items()}
    for k, ms in med.items():
        print(f"{k:10s} {ms:7.3f} ms/update")
    print(f"\nspeed-up: {med['baseline'] / med['this tree']:.2f}x")
    sums = {r["checksum"] for v in runs.values() for r in v}
    print("parameters bitwise identical: " + ("yes" if len(sums) == 1 else "NO"))


if __name__ == "__main__":
    main()
