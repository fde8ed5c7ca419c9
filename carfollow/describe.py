"""``python -m carfollow.describe PATH``: the paper's Table 1 (and Figure 3) for any dataset.

Prints, per driving style and for all drivers, mean/min/max of gap, speed, relative speed (mean
of |dv|, min/max of signed dv), time gap and acceleration (mean of |a|), and the stopped
fraction, with the driver and period counts and total minutes. Styles come from k-means (k=2)
on each driver's mean and std of speed, gap and relative speed, standardised first; the
shorter-gap cluster is "aggressive" (:func:`carfollow.stats.kmeans_styles`). When a
``drivers.csv`` with true styles lies beside the dataset (as ``python -m data_synth`` writes),
the adjusted Rand index between the k-means and the true styles is reported too.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from pathlib import Path

from . import stats
from .data.adapters import FORMATS, load_dataset
from .data.validate import DataError

#: The paper's Table 1, for reference columns in the text output.
PAPER_TABLE1 = {
    "aggressive": {"gap": 15.90, "gap_min": 0.16, "gap_max": 96.77, "speed": 10.50, "speed_min": 0.0,
                   "speed_max": 27.00, "abs_rel_speed": 0.76, "rel_speed_min": -4.90, "rel_speed_max": 4.20,
                   "time_gap": 1.73, "time_gap_min": 0.63, "time_gap_max": 22.39, "abs_acc": 0.35,
                   "acc_min": -3.65, "acc_max": 2.37, "stopped_fraction": 0.0139},
    "conservative": {"gap": 20.10, "gap_min": 0.77, "gap_max": 115.95, "speed": 9.20, "speed_min": 0.0,
                     "speed_max": 25.97, "abs_rel_speed": 0.81, "rel_speed_min": -4.82, "rel_speed_max": 4.90,
                     "time_gap": 2.28, "time_gap_min": 0.43, "time_gap_max": 63.69, "abs_acc": 0.31,
                     "acc_min": -2.94, "acc_max": 2.03, "stopped_fraction": 0.0138},
    "all": {"gap": 17.53, "gap_min": 0.16, "gap_max": 115.95, "speed": 9.99, "speed_min": 0.0,
            "speed_max": 27.00, "abs_rel_speed": 0.78, "rel_speed_min": -4.90, "rel_speed_max": 4.90,
            "time_gap": 1.94, "time_gap_min": 0.43, "time_gap_max": 63.69, "abs_acc": 0.34,
            "acc_min": -3.65, "acc_max": 2.37, "stopped_fraction": 0.0138},
}
PAPER_SCALE = {"n_drivers": 20, "n_periods": 2000, "minutes": 827}

#: (label, mean key, min key, max key) of the text table.
ROWS = (
    ("gap (m)", "gap", "gap_min", "gap_max"),
    ("speed (m/s)", "speed", "speed_min", "speed_max"),
    ("rel. speed (m/s): mean |dv|, min/max dv", "abs_rel_speed", "rel_speed_min", "rel_speed_max"),
    ("time gap (s)", "time_gap", "time_gap_min", "time_gap_max"),
    ("acceleration (m/s^2): mean |a|, min/max a", "abs_acc", "acc_min", "acc_max"),
)


def describe(path: str | Path, format: str = "auto", stop_speed: float = stats.STOP_SPEED,
             min_speed_time_gap: float = stats.MIN_SPEED_TIME_GAP, random_state: int = 0,
             allow_pickle: bool = False) -> dict:
    """``(result, dataset, styles)``: ``result`` is everything the CLI prints, as a JSON-ready dict.
    ``allow_pickle``: read ``.npy`` files of pickled objects (only files you trust)."""
    ds = load_dataset(path, format=format, allow_pickle=allow_pickle)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", stats.StyleWarning)
        styles = stats.kmeans_styles(ds, random_state=random_state)
    notes = [str(w.message) for w in caught if issubclass(w.category, stats.StyleWarning)]
    for n in notes:
        logging.getLogger(__name__).warning("%s", n)
    out = {
        "path": str(path),
        "format": ds.meta.get("format", format),
        "n_drivers": len(ds.drivers),
        "n_periods": len(ds.periods),
        "minutes": float(ds.minutes),
        "stop_speed": stop_speed,
        "min_speed_time_gap": min_speed_time_gap,
        "table1": stats.table1(ds, styles, stop_speed, min_speed_time_gap),
        "styles": styles,
        "warnings": notes,
    }
    truth = stats.true_styles(path)
    if truth is not None:
        common = [d for d in styles if d in truth]
        if common:
            out["ari"] = stats.adjusted_rand(styles, truth)
            out["true_styles"] = {d: truth[d] for d in common}
    return out, ds, styles


def _fmt(x, pct: bool = False) -> str:
    if x is None:
        return "-"
    return f"{100 * x:.2f}%" if pct else f"{x:.2f}"


def render(result: dict, paper: bool = True) -> str:
    t = result["table1"]
    lines = [(f"{result['path']} ({result['format']}): {result['n_drivers']} drivers, "
              f"{result['n_periods']} periods, {result['minutes']:.1f} min")]
    if paper:
        lines.append(f"paper (SH-NDS): {PAPER_SCALE['n_drivers']} drivers, {PAPER_SCALE['n_periods']} periods, "
                     f"{PAPER_SCALE['minutes']} min")
    n_by = {s: t[s]["n_drivers"] for s in stats.STYLES}
    lines.append(f"styles (k-means, k=2, standardised features): "
                 f"{n_by['aggressive']} aggressive, {n_by['conservative']} conservative")
    if "ari" in result:
        lines.append(f"adjusted Rand index vs drivers.csv true styles: {result['ari']:.3f}")
    lines.append(f"time gap = gap / speed on samples with speed > {result['min_speed_time_gap']:g} m/s; "
                 f"stopped = speed < {result['stop_speed']:g} m/s")
    lines.append("")
    groups = ("aggressive", "conservative", "all")
    header = f"{'':44s}" + "".join(f"{g:>24s}" for g in groups)
    lines.append(header)
    lines.append(f"{'':44s}" + "".join(f"{'mean     min      max':>24s}" for _ in groups))
    for label, k_mean, k_min, k_max in ROWS:
        cells = []
        for g in groups:
            r = t[g]
            cells.append(f"{_fmt(r[k_mean]):>8s} {_fmt(r[k_min]):>7s} {_fmt(r[k_max]):>7s}")
        lines.append(f"{label:44s}" + "".join(f"{c:>24s}" for c in cells))
        if paper:
            cells = []
            for g in groups:
                r = PAPER_TABLE1[g]
                cells.append(f"{_fmt(r[k_mean]):>8s} {_fmt(r[k_min]):>7s} {_fmt(r[k_max]):>7s}")
            lines.append(f"{'  paper':44s}" + "".join(f"{c:>24s}" for c in cells))
    cells = [f"{_fmt(t[g]['stopped_fraction'], pct=True):>24s}" for g in groups]
    lines.append(f"{'stopped fraction':44s}" + "".join(cells))
    if paper:
        cells = [f"{_fmt(PAPER_TABLE1[g]['stopped_fraction'], pct=True):>24s}" for g in groups]
        lines.append(f"{'  paper':44s}" + "".join(cells))
    cells = [f"{t[g]['n_periods']:>24d}" for g in groups]
    lines.append(f"{'periods':44s}" + "".join(cells))
    cells = [f"{t[g]['minutes']:>24.1f}" for g in groups]
    lines.append(f"{'minutes':44s}" + "".join(cells))
    for n in result.get("warnings", []):
        lines.append(f"warning: {n}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m carfollow.describe",
                                description="Print the paper's Table 1 (descriptive statistics by driving "
                                            "style) for a car-following dataset.")
    p.add_argument("path", help="dataset file or folder")
    p.add_argument("--format", default="auto", choices=("auto",) + FORMATS)
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--allow-pickle", action="store_true",
                   help="read .npy event files of pickled objects (e.g. the TransFollower files); unpickling can "
                        "run code from the file: only for files you trust")
    p.add_argument("--figure", metavar="OUT.png", help="also write Figure 3 (speed vs gap / time gap)")
    p.add_argument("--force", action="store_true", help="overwrite the --figure file if it exists")
    p.add_argument("--stop-speed", type=float, default=stats.STOP_SPEED,
                   help=f"speed below which a sample counts as stopped, m/s (default {stats.STOP_SPEED})")
    p.add_argument("--min-speed-time-gap", type=float, default=stats.MIN_SPEED_TIME_GAP,
                   help="time gap uses samples faster than this, m/s "
                        f"(default {stats.MIN_SPEED_TIME_GAP})")
    p.add_argument("--no-paper", action="store_true", help="do not print the paper's values")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    if args.figure and Path(args.figure).exists() and not args.force:
        print(f"error: {args.figure} exists; pass --force to overwrite it, or name another file", file=sys.stderr)
        return 2
    try:
        result, ds, styles = describe(args.path, args.format, args.stop_speed, args.min_speed_time_gap,
                                      allow_pickle=args.allow_pickle)
    except (FileNotFoundError, DataError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.figure:
        stats.figure3(ds, styles, args.figure, min_speed_time_gap=args.min_speed_time_gap)
        result["figure"] = str(args.figure)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(render(result, paper=not args.no_paper))
        if args.figure:
            print(f"Figure 3 written to {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
