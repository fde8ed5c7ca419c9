"""``python -m data_synth --out DIR --seed 0``: write a synthetic car-following dataset."""

from __future__ import annotations

import argparse
import logging
import sys
import time

from .generate import GeneratorConfig, write


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m data_synth",
        description="Generate synthetic radar logs of human drivers, extract car-following periods with "
                    "the paper's filter and write DIR/dataset.parquet (package format) and DIR/drivers.csv.")
    p.add_argument("--out", required=True, help="output folder (must be empty or absent unless --force)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--drivers", type=int, default=20, help="number of drivers (default 20)")
    p.add_argument("--periods", type=int, default=100, help="car-following periods per driver (default 100)")
    p.add_argument("--calibration", type=int, default=70,
                   help="periods per driver in the calibration split, the rest validation (default 70)")
    p.add_argument("--aggressive-fraction", type=float, default=0.5,
                   help="share of aggressive drivers (default 0.5)")
    p.add_argument("--trip-seconds", type=float, default=1500.0, help="length of one simulated trip, s")
    p.add_argument("--spread", type=float, default=1.0,
                   help="scale of the within-style spread of driver parameters (default 1)")
    p.add_argument("--platoons", type=int, default=0,
                   help="instead of radar periods, write this many platoon runs: all drivers in a chain behind "
                        "one leader, one period each per run, with the platoon columns (docs/data.md)")
    p.add_argument("--platoon-seconds", type=float, default=120.0, help="length of a platoon run, s (default 120)")
    p.add_argument("--force", action="store_true", help="overwrite the dataset files in a non-empty DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    cfg = GeneratorConfig(drivers=args.drivers, periods=args.periods, calibration=args.calibration,
                          aggressive_fraction=args.aggressive_fraction, seed=args.seed,
                          trip_seconds=args.trip_seconds, spread=args.spread)
    t0 = time.perf_counter()
    try:
        if args.platoons:
            from .platoon import PlatoonConfig, write_platoons

            runs = args.platoons
            out = write_platoons(cfg, PlatoonConfig(runs=runs, calibration=round(0.7 * runs),
                                                    seconds=args.platoon_seconds), args.out, force=args.force)
        else:
            out = write(cfg, args.out, force=args.force, progress=not args.quiet)
    except (FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    logging.getLogger("data_synth").info("wrote %s/dataset.parquet and drivers.csv in %.1f s",
                                         out, time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
