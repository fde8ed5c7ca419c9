"""``python -m carfollow.sumo vtypes CKPT... --out types.xml [--styles results.json]``

Writes calibrated IDM checkpoints as SUMO vTypes: one per driver (id ``driver-<checkpoint stem>``)
and, given the driving styles (a reproduce run's results.json, or a JSON ``{driver: style}``),
one per style (id ``style-<style>``, the median of its drivers' parameters).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .vtypes import archetype_params, checkpoint_params, sumo_options, write_vtypes


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m carfollow.sumo", description=__doc__.split("\n\n")[1])
    sub = p.add_subparsers(dest="command", required=True)
    v = sub.add_parser("vtypes", help="IDM checkpoints -> SUMO vType file")
    v.add_argument("checkpoints", nargs="+", type=Path, help="IDM checkpoints (.pt); the file stem is the driver")
    v.add_argument("--out", type=Path, required=True, help="vType file to write (never overwritten)")
    v.add_argument("--styles", type=Path, help="results.json of a reproduce run, or a JSON {driver: style}")
    v.add_argument("--step-length", type=float, default=0.1, help="SUMO step length, s (default 0.1)")
    return p


def read_styles(path: Path) -> dict[str, str]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read driving styles ({e})") from e
    styles = data.get("styles", data) if isinstance(data, dict) else None
    if not isinstance(styles, dict) or not all(isinstance(s, str) for s in styles.values()):
        raise ValueError(f"{path}: expected a JSON object {{driver: style}} or a results.json with 'styles'")
    return {str(d): s for d, s in styles.items()}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    drivers, max_dec = {}, set()
    for path in args.checkpoints:
        got = checkpoint_params(path)
        if path.stem in drivers:
            raise SystemExit(f"{path}: a second checkpoint for driver {path.stem!r}")
        drivers[path.stem] = got["params"]
        max_dec.add(got["max_deceleration"])
    if len(max_dec) > 1:
        raise SystemExit(f"checkpoints disagree on max_deceleration {sorted(max_dec)}: export them separately")
    vtypes = {f"driver-{d}": p for d, p in drivers.items()}
    if args.styles is not None:
        vtypes.update({f"style-{s}": p for s, p in archetype_params(drivers, read_styles(args.styles)).items()})
    out = write_vtypes(args.out, vtypes, args.step_length, max_dec.pop())
    print(f"{out}: {len(vtypes)} vType(s); run SUMO with {' '.join(sumo_options(args.step_length))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
