"""Readers that turn files on disk into a validated :class:`Dataset` in SI units.

Formats:

* ``native``: the package's long table (``.parquet`` or ``.csv``, or a folder holding
  ``dataset.parquet``/``dataset.csv``), documented in ``docs/data.md``;
* ``ngsim_i80``: a folder with ``manifest.csv`` and one CSV per leader/follower pair, in feet;
* ``transfollower``: ``.npy`` object arrays of T x 4 events (spacing, speed, relative speed,
  leader speed), in metres, as used by TransFollower/FollowNet; also a dict of arrays (a pickled
  dict in a ``.npy``, or a MATLAB ``.mat`` file) whose ``states`` key holds such events.
"""

from __future__ import annotations

import logging
import pickle
from pathlib import Path

import numpy as np
import pandas as pd

from .dataset import NATIVE_COLUMNS, PLATOON_COLUMNS, REQUIRED_NATIVE_COLUMNS, SPLITS, Dataset, Period
from .validate import (
    DataError,
    ValidationOptions,
    check_consistency,
    check_finite,
    check_keys,
    check_period,
    check_platoons,
    check_units,
    regular_time,
    require_columns,
    resample_uniform,
    row_of,
)

log = logging.getLogger(__name__)

FOOT = 0.3048  # m
FORMATS = ("native", "ngsim_i80", "transfollower")
NGSIM_COLUMNS = ("t", "v_follower", "v_leader", "spacing")
NGSIM_SPLITS = {"train": "calibration", "test": "validation"}
TRANSFOLLOWER_SPLITS = {"val": "calibration", "test": "validation"}
#: Columns of a T x 4 event (TransFollower / FollowNet order; SI units).
EVENT_COLUMNS = ("spacing", "v_follower", "rel_speed", "v_leader")
#: The key of a dict-of-arrays event file that holds the events.
EVENT_KEY = "states"


def detect_format(path: str | Path) -> str:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir():
        if (path / "manifest.csv").exists():
            return "ngsim_i80"
        if any(path.glob("*.npy")) or any(path.glob("*.mat")):
            return "transfollower"
        if (path / "dataset.parquet").exists() or (path / "dataset.csv").exists():
            return "native"
        raise DataError(f"{path}: cannot tell the format of this folder (no manifest.csv, *.npy or dataset.*)")
    if path.suffix in (".npy", ".mat"):
        return "transfollower"
    if path.suffix in (".parquet", ".csv"):
        return "native"
    raise DataError(f"{path}: unknown file type {path.suffix!r}; pass the format explicitly")


def load_dataset(path: str | Path, format: str = "auto", options: ValidationOptions | None = None,
                 split_seed: int = 0, calibration_fraction: float = 0.7, allow_pickle: bool = False) -> Dataset:
    """Read any supported format (``auto`` detects it) into a validated dataset.

    ``split_seed`` and ``calibration_fraction`` draw the split of files that carry none (native
    tables without a ``split`` column, event files not named ``val*``/``test*``); the NGSIM
    manifest's split is fixed. ``.npy`` files holding pickled objects (event object arrays,
    dicts) are refused unless ``allow_pickle``: unpickling can run code from the file.
    """
    options = options or ValidationOptions()
    if not 0.0 < calibration_fraction < 1.0:
        raise ValueError(f"calibration_fraction={calibration_fraction} must be between 0 and 1 (data.calibration_fraction)")
    fmt = detect_format(path) if format in ("auto", None, "") else format
    if fmt not in FORMATS:
        raise ValueError(f"unknown data format {fmt!r}; expected one of {FORMATS} or 'auto'")
    split = {"split_seed": split_seed, "calibration_fraction": calibration_fraction}
    if fmt == "native":
        ds = read_native(Path(path), options, **split)
    elif fmt == "ngsim_i80":
        ds = read_ngsim_i80(Path(path), options)
    else:
        ds = read_transfollower(Path(path), options, allow_pickle=allow_pickle, **split)
    ds.meta.setdefault("format", fmt)
    return ds


def finish(periods: list[Period], source: str, name: str, options: ValidationOptions) -> Dataset:
    if not periods:
        raise DataError(f"{source}: no car-following periods found")
    check_units(periods, options, source, options.dt)
    check_consistency(periods, options, options.dt)
    return Dataset(periods, name=name, source=source, dt=options.dt)


def _period_from_columns(t, cols: dict, meta: dict, options: ValidationOptions, row_offset: int) -> Period:
    source = meta["source"]
    if not regular_time(t, options, source, row_offset):
        t, cols = resample_uniform(t, cols, options.dt)
        row_offset = row_of(row_offset, 0)  # resampled samples sit between rows: count from the first
    p = Period(
        driver=str(meta["driver"]), period=str(meta["period"]), split=meta["split"],
        v_leader=cols["v_leader"], v_follower=cols["v_follower"], spacing=cols["spacing"],
        a_follower=cols.get("a_follower"), t0=float(t[0]), source=source,
    )
    check_period(p, options, row_offset)
    return p


# --- native ------------------------------------------------------------------------------------
def read_native(path: Path, options: ValidationOptions, split_seed: int = 0,
                calibration_fraction: float = 0.7) -> Dataset:
    if path.is_dir():
        path = path / "dataset.parquet" if (path / "dataset.parquet").exists() else path / "dataset.csv"
    source = str(path)
    frame = read_table(path)
    require_columns(frame, REQUIRED_NATIVE_COLUMNS, source)
    unknown = [c for c in frame.columns if c not in NATIVE_COLUMNS + PLATOON_COLUMNS]
    if unknown:
        log.debug("%s: ignoring extra column(s) %s", source, unknown)
    check_finite(frame, ["t", "v_leader", "v_follower", "spacing"], source, row_offset=2 if path.suffix == ".csv" else 0)
    row_base = 2 if path.suffix == ".csv" else 0  # header line + 1-based rows in a CSV editor
    has_split = "split" in frame.columns
    check_keys(frame, ["driver", "period"] + (["split"] if has_split else []), source, row_base)
    if has_split:
        bad = ~frame["split"].isin(SPLITS)
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise DataError(f"{source}, column 'split', row {row_base + i}: {frame['split'].iloc[i]!r} "
                            f"is not one of {SPLITS}")
    has_acc = "a_follower" in frame.columns
    has_platoon = _platoon_columns(frame, source, row_base)
    frame = frame.reset_index(drop=True)
    frame["_row"] = np.arange(len(frame))
    periods = []
    for (driver, period), g in frame.groupby(["driver", "period"], sort=False):
        g = g.sort_values("t", kind="stable")
        cols = {c: g[c].to_numpy(dtype=float) for c in ("v_leader", "v_follower", "spacing")}
        if has_acc:
            acc = g["a_follower"].to_numpy(dtype=float)
            if np.isfinite(acc).all():
                cols["a_follower"] = acc
        split = g["split"].iloc[0] if has_split else ""
        meta = {"source": source, "driver": driver, "period": period, "split": split}
        p = _period_from_columns(g["t"].to_numpy(dtype=float), cols, meta, options, row_base + g["_row"].to_numpy())
        if has_platoon:
            p.platoon, p.platoon_position = _platoon_of(g, source, row_base, driver, period)
        periods.append(p)
    if has_platoon:
        check_platoons(periods, options, source)
    if not has_split:
        log.info("%s: no 'split' column; drawing %.0f%% calibration per driver (seed %d)",
                 source, 100 * calibration_fraction, split_seed)
        assign_splits(periods, calibration_fraction, split_seed)
    return finish(periods, source, path.stem, options)


def _platoon_columns(frame: pd.DataFrame, source: str, row_base: int) -> bool:
    """Whether the table has the optional platoon columns (both or neither; positions whole numbers >= 1)."""
    present = [c for c in PLATOON_COLUMNS if c in frame.columns]
    if not present:
        return False
    if len(present) == 1:
        missing = [c for c in PLATOON_COLUMNS if c not in present]
        raise DataError(f"{source}: column {present[0]!r} needs column {missing[0]!r} too (docs/data.md, Platoons)")
    in_platoon = frame["platoon"].notna() & (frame["platoon"].astype(str) != "")
    pos = pd.to_numeric(frame["platoon_position"], errors="coerce")
    bad = in_platoon & ~((pos >= 1) & (pos == pos.round()))
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        raise DataError(f"{source}, column 'platoon_position', row {row_base + i}: "
                        f"{frame['platoon_position'].iloc[i]} is not a whole number >= 1 "
                        "(1 = right behind the platoon's first car)")
    return True


def _platoon_of(g: pd.DataFrame, source: str, row_base: int, driver, period) -> tuple[str, int]:
    ids = g["platoon"].where(g["platoon"].notna(), "").astype(str)
    pos = pd.to_numeric(g["platoon_position"], errors="coerce")
    if ids.nunique() > 1 or pos.nunique(dropna=False) > 1:
        raise DataError(f"{source}, row {row_base + int(g['_row'].iloc[0])}: period {period!r} of driver {driver!r} "
                        "changes platoon or platoon_position within the period")
    pid = ids.iloc[0]
    return (pid, int(pos.iloc[0])) if pid else ("", 0)


#: What a file's first bytes say it is.
MAGIC = ((b"PAR1", "Parquet"), (b"\x93NUMPY", "a NumPy .npy array"), (b"PK\x03\x04", "a zip archive (Excel?)"),
         (b"\x89HDF", "HDF5"))
EXPECTED = {".parquet": "Parquet", ".csv": "CSV text"}


def sniff(path: Path) -> str:
    """The format a file's content has, whatever its name says: one of MAGIC's, ``CSV text``,
    ``empty`` or ``unknown binary``."""
    with open(path, "rb") as f:
        head = f.read(4096)
    if not head:
        return "empty"
    for magic, what in MAGIC:
        if head.startswith(magic):
            return what
    return "unknown binary" if b"\0" in head else "CSV text"


def read_table(path: Path) -> pd.DataFrame:
    """A native ``.parquet`` or ``.csv`` file as a frame; a file whose content is another format
    than its name says gets an error naming both."""
    source, real = str(path), sniff(path)
    expected = EXPECTED.get(path.suffix, "CSV text")
    if real == "empty":
        raise DataError(f"{source}: the file is empty")
    if real != expected:
        raise DataError(f"{source}: named {path.suffix or 'without a suffix'} but its content is {real}, not "
                        f"{expected}; rename it to the suffix of its real format, or convert it")
    try:
        return pd.read_parquet(path) if path.suffix == ".parquet" else _read_csv(path)
    except pd.errors.EmptyDataError:
        raise DataError(f"{source}: the file is empty") from None
    except (ValueError, OSError, UnicodeDecodeError) as e:
        raise DataError(f"{source}: not a readable {expected} file ({type(e).__name__}: {e})") from None


#: Columns that name things (ids, splits): text, never numbers.
KEY_COLUMNS = ("driver", "period", "split", "platoon")


def _read_csv(path: Path) -> pd.DataFrame:
    """A CSV with its key columns read as the text they are: as numbers, ids ``3`` and ``03`` (or
    ``1e3`` and ``1000``) would become one driver, and an id ``NA`` a blank. Only an empty cell is
    blank there; the other columns keep pandas' missing-value words (``NaN``, ``NA``, ...)."""
    from pandas._libs.parsers import STR_NA_VALUES

    header = pd.read_csv(path, nrows=0).columns
    keys = [c for c in header if c in KEY_COLUMNS]
    return pd.read_csv(path, dtype={c: str for c in keys}, keep_default_na=False,
                       na_values={c: sorted(STR_NA_VALUES) for c in header if c not in keys})


def assign_splits(periods: list[Period], calibration_fraction: float = 0.7, seed: int = 0) -> None:
    """Draw, per driver, ``calibration_fraction`` of the periods for calibration (the paper's 70/30)."""
    rng = np.random.default_rng(seed)
    by_driver: dict[str, list[Period]] = {}
    for p in periods:
        by_driver.setdefault(p.driver, []).append(p)
    for group in by_driver.values():
        n_cal = int(round(calibration_fraction * len(group)))
        order = rng.permutation(len(group))
        for rank, i in enumerate(order):
            group[i].split = "calibration" if rank < n_cal else "validation"


# --- NGSIM I-80 pairs ----------------------------------------------------------------------------
def read_ngsim_i80(path: Path, options: ValidationOptions) -> Dataset:
    manifest_path = path / "manifest.csv"
    try:
        manifest = pd.read_csv(manifest_path)
    except pd.errors.EmptyDataError:
        raise DataError(f"{manifest_path}: the manifest is empty") from None
    require_columns(manifest, ("src", "follower", "leader", "split", "path"), str(manifest_path))
    units = set(manifest["units"]) if "units" in manifest.columns else {"ft"}
    if units - {"ft", "m"} or len(units) != 1:
        raise DataError(f"{manifest_path}, column 'units': expected one of 'ft' or 'm', found {sorted(units)}")
    scale = FOOT if units == {"ft"} else 1.0
    periods = []
    for i, row in manifest.iterrows():
        split = NGSIM_SPLITS.get(row["split"])
        if split is None:
            raise DataError(f"{manifest_path}, column 'split', row {i + 2}: {row['split']!r} is not train/test")
        file = path / row["path"]
        source = str(file)
        try:
            frame = pd.read_csv(file)
        except FileNotFoundError:
            raise DataError(f"{manifest_path}, row {i + 2}: listed file {file} does not exist") from None
        except pd.errors.EmptyDataError:
            raise DataError(f"{source}: the file is empty") from None
        require_columns(frame, NGSIM_COLUMNS, source)
        check_finite(frame, NGSIM_COLUMNS, source, row_offset=2)
        cols = {c: frame[c].to_numpy(dtype=float) * scale for c in ("v_leader", "v_follower", "spacing")}
        if "a_follower" in frame.columns and np.isfinite(frame["a_follower"]).all():
            cols["a_follower"] = frame["a_follower"].to_numpy(dtype=float) * scale
        meta = {"source": source, "driver": f"{row['src']}:{row['follower']}",
                "period": f"{row['src']}:{row['follower']}-{row['leader']}", "split": split}
        periods.append(_period_from_columns(frame["t"].to_numpy(dtype=float), cols, meta, options, 2))
    return finish(periods, str(path), "ngsim_i80", options)


# --- TransFollower T x 4 arrays -------------------------------------------------------------------
def read_transfollower(path: Path, options: ValidationOptions, allow_pickle: bool = False, split_seed: int = 0,
                       calibration_fraction: float = 0.7) -> Dataset:
    files = sorted([*path.glob("*.npy"), *path.glob("*.mat")]) if path.is_dir() else [path]
    periods = []
    for file in files:
        stem = file.stem.split("_")[0].lower()
        split = TRANSFOLLOWER_SPLITS.get(stem)
        events = read_events(file, allow_pickle)
        if len(events) == 0:
            raise DataError(f"{file}: the file holds no events")
        found = []
        for k, ev in enumerate(events):
            try:
                ev = np.asarray(ev, dtype=float)
            except (TypeError, ValueError):
                raise DataError(f"{where_event(file, k)}: holds a {type(ev).__name__}, not a T x 4 array of "
                                "numbers") from None
            if ev.ndim != 2 or ev.shape[1] != 4:
                raise DataError(f"{file}, event {k}: shape {ev.shape}, expected T x 4 "
                                "(spacing, speed, relative speed, leader speed)")
            source = f"{file}[{k}]"
            bad = ~np.isfinite(ev)
            if bad.any():
                r, c = np.argwhere(bad)[0]
                raise DataError(f"{where_event(file, k)}, column {EVENT_COLUMNS[c]!r}, row {r}: NaN or infinite value")
            p = Period(driver=f"{file.stem}:{k:04d}", period=f"{file.stem}:{k:04d}", split=split or "calibration",
                       v_leader=ev[:, 3].copy(), v_follower=ev[:, 1].copy(), spacing=ev[:, 0].copy(),
                       source=source)
            check_period(p, options)
            found.append(p)
        if split is None:  # a file named neither val* nor test*: its events are split at random
            log.info("%s: no split in the file name (val*/test*); drawing %.0f%% of its events for calibration "
                     "(seed %d)", file, 100 * calibration_fraction, split_seed)
            draw_event_splits(found, calibration_fraction, split_seed)
        periods += found
    return finish(periods, str(path), "ngsim_transfollower", options)


def draw_event_splits(periods: list[Period], calibration_fraction: float, seed: int) -> None:
    """``calibration_fraction`` of the events of one file for calibration, the rest validation
    (each event is its own driver, so :func:`assign_splits` per driver would keep them all)."""
    order = np.random.default_rng(seed).permutation(len(periods))
    n_cal = int(round(calibration_fraction * len(periods)))
    for rank, i in enumerate(order):
        periods[i].split = "calibration" if rank < n_cal else "validation"


def read_events(file: Path, allow_pickle: bool = False) -> list:
    """The T x 4 events of one file: a ``.npy`` numeric block ``(N, T, 4)`` or ``(T, 4)``, a
    ``.npy`` object array of events, or a dict of arrays (a pickled dict in a ``.npy``, or a
    ``.mat`` file) whose :data:`EVENT_KEY` entry holds them. Anything else is a ``DataError``
    naming the file and what it holds."""
    if file.suffix == ".mat":
        payload = _load_mat(file)
    else:
        arr = _load_npy(file, allow_pickle)
        if arr.dtype != object:
            return _event_list(arr, file, "the array")
        if arr.ndim != 0:
            return list(arr.reshape(-1))
        payload = arr.item()
        if not isinstance(payload, dict):
            raise DataError(f"{file}: holds one pickled {type(payload).__name__}, not events (an object array of "
                            f"T x 4 arrays, an (N, T, 4) array, or a dict with key {EVENT_KEY!r})")
    keys = [str(k) for k in payload if not str(k).startswith("__")]  # loadmat adds __header__ & co
    if EVENT_KEY not in payload:
        raise DataError(f"{file}: a dict of arrays with keys {keys}; the events must be under key {EVENT_KEY!r} "
                        f"(each T x 4: {', '.join(EVENT_COLUMNS)}; docs/data.md), or convert the file to the "
                        "package's table (docs/data.md)")
    ignored = [k for k in keys if k != EVENT_KEY]
    if ignored:
        log.info("%s: reading the events of key %r; ignoring key(s) %s", file, EVENT_KEY, ignored)
    return _event_list(payload[EVENT_KEY], file, f"key {EVENT_KEY!r}")


def _event_list(x, file: Path, what: str) -> list:
    if isinstance(x, (list, tuple)):  # events of different lengths
        return [np.asarray(ev) for ev in x]
    x = np.asarray(x)
    if x.dtype == object:  # a list of events; MATLAB cell arrays arrive as (1, N) or (N, 1)
        return [np.asarray(ev) for ev in x.reshape(-1)]
    if x.ndim == 3:
        return list(x)
    if x.ndim == 2:
        return [x]
    raise DataError(f"{file}: {what} has shape {x.shape}; expected events T x 4, (N, T, 4) or a list of T x 4")


def _load_npy(file: Path, allow_pickle: bool) -> np.ndarray:
    try:
        return np.load(file, allow_pickle=False)
    except ValueError as e:
        if "allow_pickle" not in str(e):
            raise DataError(f"{file}: not a readable .npy array ({e})") from None
    except (OSError, EOFError) as e:
        raise DataError(f"{file}: not a readable .npy array ({e})") from None
    if not allow_pickle:
        raise DataError(f"{file}: holds pickled Python objects (an object array or a dict); unpickling can run code "
                        "from the file (CVE-2019-6446), so it is refused. For a file you trust, opt in with "
                        "data.allow_pickle=true (load_dataset(..., allow_pickle=True)); or save the events as a "
                        "numeric (N, T, 4) array or the package's table (docs/data.md), which need no pickle")
    log.info("%s: unpickling the file's objects (data.allow_pickle=true: only for files you trust)", file)
    try:
        return np.load(file, allow_pickle=True)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError) as e:
        raise DataError(f"{file}: not a readable .npy file ({type(e).__name__}: {e})") from None


def _load_mat(file: Path) -> dict:
    import scipy.io
    from scipy.io.matlab import MatReadError

    try:
        return scipy.io.loadmat(file)
    except NotImplementedError:
        raise DataError(f"{file}: a MATLAB v7.3 (HDF5) file, which scipy cannot read; save it with "
                        "save(..., '-v7') or convert it to the package's table (docs/data.md)") from None
    except (MatReadError, ValueError, OSError, TypeError, IndexError, EOFError) as e:
        # scipy reports a foreign or truncated file with whichever error its parser hits first
        raise DataError(f"{file}: not a readable .mat file ({type(e).__name__}: {e})") from None


def where_event(file: Path, k: int) -> str:
    return f"{file}, event {k}"
