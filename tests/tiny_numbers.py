"""The numbers of the tiny profile that a refactor must leave unchanged (tests/data/tiny_numbers.json,
from the tiny run of edc2c65): per model, seed and driver the intra-driver validation and
calibration errors, the inter-driver matrices, the reference rows' errors and the comparison's
intervals.

    .venv/bin/python -m tests.tiny_numbers reports/tiny/results.json > tests/data/tiny_numbers.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

STORED = Path(__file__).resolve().parent / "data" / "tiny_numbers.json"
METRICS = ("spacing_rmspe", "speed_rmspe", "collisions")


def tiny_numbers(results: dict) -> dict:
    models = {}
    for m, r in results["models"].items():
        models[m] = {s: {"intra": {d: [v[k] for k in METRICS] for d, v in sorted(e["intra"].items())},
                         "calibration": {d: [v[k] for k in METRICS] for d, v in sorted(e["calibration"].items())},
                         "inter_spacing_rmspe": (e.get("inter") or {}).get("spacing_rmspe")}
                     for s, e in sorted(r["per_seed"].items())}
    floors = {f: {d: [v[k] for k in ("spacing_rmspe", "speed_rmspe")] for d, v in sorted((r.get("intra") or {}).items())}
              for f, r in results["floors"].items()}
    ci = {m: {k: [c.get("mean"), c.get("low"), c.get("high")] for k, c in sorted(v.items())}
          for m, v in results["comparison"]["ci"].items()}
    adapt = [[r["source"], r["target"], r["spacing_rmspe"]] for r in (results.get("adaptivity") or {}).get("runs", [])]
    return {"styles": results["styles"], "models": models, "floors": floors, "ci": ci, "adaptivity": adapt}


def flat(x, prefix: str = "") -> dict:
    """Nested dicts and lists as {path: leaf}."""
    if isinstance(x, dict):
        return {k: v for key, val in x.items() for k, v in flat(val, f"{prefix}/{key}").items()}
    if isinstance(x, list):
        return {k: v for i, val in enumerate(x) for k, v in flat(val, f"{prefix}[{i}]").items()}
    return {prefix: x}


if __name__ == "__main__":
    print(json.dumps(tiny_numbers(json.loads(Path(sys.argv[1]).read_text())), indent=0, sort_keys=True))
