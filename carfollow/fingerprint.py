"""What a result was computed from: settings, data content and code, in one comparable record.

Every job (a ``carfollow.train`` job, the pipeline's derived stages) stores a fingerprint beside
its results and reuses them only when a fresh fingerprint matches; otherwise the caller redoes
the work or refuses, naming what changed (:func:`changes`).

- settings: the resolved config, less the keys that cannot change a result (threads, progress,
  force, output paths, labels); the caller names them.
- data: a content hash of the data file, or of every file of a data folder (synthetic data
  included: its files are what the generator wrote from its config and seed).
- code: the package version and a hash of the source files of the code the result was computed
  by, not of the whole package: the import closure (:func:`closure`) of the modules that compute
  it (a train job: ``carfollow.train`` and its kind's module; a pipeline stage: its own module,
  and the kind's where it loads models), found statically by reading every ``import`` /
  ``from ... import`` statement of every module reached (relative ones and those inside
  functions included), with each module's parent packages. So an edit of ``carfollow/traffic``
  or ``carfollow/sumo`` refits no model, an edit of the IDM leaves DDPG's jobs alone, and an edit
  of the simulator or the data layer refits every kind. The record (:func:`code`) names what it
  is the code of and every file in it with its own hash, so :func:`changes` can say which files
  changed. It needs no git: it works the same from a git checkout, an editable install without
  ``.git`` or an installed wheel, and it sees uncommitted edits, which a git revision would not.
"""

from __future__ import annotations

import ast
import hashlib
import json
import logging
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path

from omegaconf import DictConfig, ListConfig

from . import __version__
from .errors import JobRefused

log = logging.getLogger(__name__)
PACKAGE = Path(__file__).resolve().parent
PACKAGE_NAME = __name__.partition(".")[0]
#: Source folders whose edits cannot change a computed result.
RENDER_ONLY = ("report",)


def _module_file(name: str, root: Path) -> Path | None:
    """The source file of module ``name`` (``carfollow.sim.simulator``) under the package folder
    ``root``, or None when it is not a module of the package (an attribute, another package)."""
    parts = name.split(".")
    if parts[0] != PACKAGE_NAME:
        return None
    base = root.joinpath(*parts[1:])
    for path in (base / "__init__.py", base.with_suffix(".py")):
        if path.is_file():
            return path
    return None


@lru_cache(maxsize=512)
def _imported_names(path: str, module: str, size: int, mtime_ns: int) -> tuple[tuple[str, ...], ...]:
    """Every ``import``/``from ... import`` statement of module ``module`` (its file ``path``),
    anywhere in it (inside functions too), as (absolute module, names imported from it), relative
    imports resolved; cached by the file's size and mtime."""
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    try:
        tree = ast.parse(Path(path).read_bytes(), filename=path)
    except SyntaxError as e:
        raise SyntaxError(f"{path}: cannot be parsed to fingerprint the code that imports it: {e}") from e
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name,) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                up = package.split(".")
                base = ".".join(up[:len(up) - (node.level - 1)]) if node.level - 1 < len(up) else ""
                target = ".".join(p for p in (base, node.module) if p)
            else:
                target = node.module or ""
            out.append((target, *(alias.name for alias in node.names if alias.name != "*")))
    return tuple(out)


def closure(modules: Iterable[str], root: Path | None = None) -> list[str]:
    """The modules of the package that importing ``modules`` runs, found statically: every
    ``import``/``from ... import`` statement of each module (relative ones resolved, those inside
    functions included), followed within the package, with every module's parent packages
    (their ``__init__``, which an import runs first). Names are module names, sorted. What is
    imported by a computed name (``importlib.import_module(f"...{name}")``, as
    ``models.load_all`` does for every kind) is not followed: a job runs the kind it names, not
    every kind the registry could load. ``root``: the package folder (default: this package's;
    tests pass a copy)."""
    root = PACKAGE if root is None else Path(root)
    modules = list(modules)
    for name in modules:
        if _module_file(name, root) is None:
            raise ModuleNotFoundError(f"{name}: not a module of the package at {root}")
    seen: dict[str, Path] = {}
    todo = list(modules)
    for name in todo:
        if name in seen:
            continue
        path = _module_file(name, root)
        if path is None:  # another package's module, or an attribute imported from a module
            continue
        seen[name] = path
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # the parent packages
        st = path.stat()
        for target, *names in _imported_names(str(path), name, st.st_size, st.st_mtime_ns):
            todo.append(target)
            todo += [f"{target}.{n}" for n in names]  # ``from pkg import submodule``
    return sorted(seen)


def _source(name: str, root: Path) -> tuple[str, bytes]:
    path = _module_file(name, root)
    return f"{PACKAGE_NAME}/{path.relative_to(root).as_posix()}", path.read_bytes()


def _outside_source(name: str) -> tuple[str, bytes]:
    """The source of a module of another package (found by the import system, not followed
    further: its own imports are that package's business)."""
    import importlib.util

    spec = importlib.util.find_spec(name)
    if spec is None or not spec.origin or not Path(spec.origin).is_file():
        raise ModuleNotFoundError(f"{name}: no source file to fingerprint")
    return f"{name.replace('.', '/')}.py", Path(spec.origin).read_bytes()


def code(modules: Iterable[str], of: str, root: Path | None = None) -> dict:
    """The code part of a fingerprint for a result computed by ``modules`` (and what they
    import): ``{"of": of, "version": "<version>+<sha1 of their sources, 12 hex>", "modules":
    {"carfollow/<file>": <its sha1, 12 hex>}}``. ``of`` names what ran (a kind, a
    stage) for :func:`changes`; the per-file hashes let it name the files that changed."""
    root = PACKAGE if root is None else Path(root)
    modules = list(modules)
    # a kind of another package (a ``carfollow.models`` entry point): its own module's source
    outside = [m for m in modules if m.partition(".")[0] != PACKAGE_NAME]
    files = dict(_source(name, root) for name in closure([m for m in modules if m not in outside], root))
    files.update(_outside_source(m) for m in outside)
    h = hashlib.sha1()
    for rel in sorted(files):
        h.update(rel.encode() + b"\0" + files[rel] + b"\0")
    return {"of": of, "version": f"{__version__}+{h.hexdigest()[:12]}",
            "modules": {rel: hashlib.sha1(files[rel]).hexdigest()[:12] for rel in sorted(files)}}


def code_version(modules: Iterable[str] | None = None, root: Path | None = None) -> str:
    """``<version>+<12 hex digits of the sha1 over the sources>``: those of the closure of
    ``modules`` (:func:`closure`), or, without ``modules``, of every source file of the package
    less ``carfollow/report/`` (for a result that depends on no one entry point)."""
    if modules is not None:
        return code(modules, "", root)["version"]
    root = PACKAGE if root is None else Path(root)
    h = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] in RENDER_ONLY or "__pycache__" in rel.parts:
            continue
        h.update(rel.as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return f"{__version__}+{h.hexdigest()[:12]}"


def _files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    # hidden names are temporary files of writers (``.x.tmp-<pid>``), not data
    return sorted(p for p in path.rglob("*") if p.is_file()
                  and not any(part.startswith(".") for part in p.relative_to(path).parts))


@lru_cache(maxsize=64)
def _digest(path: str, stamp: tuple) -> str:
    h = hashlib.sha1()
    root = Path(path)
    for f in _files(root):
        h.update((f.relative_to(root).as_posix() if root.is_dir() else f.name).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()


def data_digest(path: str | Path) -> str:
    """sha1 of the file's bytes, or of a folder's files (relative names and bytes, sorted);
    ``""`` when ``path`` does not exist. Cached per process by (size, mtime) of every file."""
    path = Path(path)
    if not str(path) or not path.exists():
        return ""
    path = path.resolve()
    stamp = tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in _files(path))
    return _digest(str(path), stamp)


def settings(node, skip: tuple[str, ...] = ()) -> dict:
    """``node`` (a DictConfig) as plain, resolved values, less the dotted keys in ``skip``
    (``"threads"``, ``"data.path"``). Keys are resolved one by one, so a skipped key may hold
    an interpolation that cannot be resolved here (``${hydra:runtime.output_dir}``)."""
    def plain(n, prefix: str):
        if isinstance(n, DictConfig):
            return {str(k): plain(n[k], f"{prefix}{k}.") for k in n.keys() if f"{prefix}{k}" not in skip}
        if isinstance(n, ListConfig):
            return [plain(v, prefix) for v in n]
        if isinstance(n, dict):
            return {str(k): plain(v, f"{prefix}{k}.") for k, v in n.items() if f"{prefix}{k}" not in skip}
        if isinstance(n, (list, tuple)):
            return [plain(v, prefix) for v in n]
        return n

    return json.loads(json.dumps(plain(node, ""), sort_keys=True, default=str))


def make(settings_: dict, data: str, code: dict | str | None = None) -> dict:
    """The fingerprint record stored beside a result (``code``: a :func:`code` record, a version
    string, or None for the whole package's :func:`code_version`)."""
    return {"settings": settings_, "data": data, "code": code_version() if code is None else code}


def key(fp: dict) -> str:
    """A short stable hash of a fingerprint, for file names and one-string comparisons."""
    return hashlib.sha1(json.dumps(fp, sort_keys=True).encode()).hexdigest()


def _flat(d, prefix: str = "") -> dict:
    if not isinstance(d, dict):
        return {prefix.rstrip("."): d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {f"{prefix}{k}": v})
    return out


def changes(old: dict | None, new: dict) -> list[str]:
    """What differs between a stored fingerprint and a fresh one, one line each (empty: same)."""
    if not old:
        return ["no fingerprint recorded (written by an older version of carfollow)"]
    out = []
    a, b = _flat(old.get("settings", {})), _flat(new.get("settings", {}))
    missing = object()
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, missing), b.get(k, missing)
        if va != vb:
            out.append(f"{k}: {'(unset)' if va is missing else va!r} -> {'(unset)' if vb is missing else vb!r}")
    if old.get("data") != new.get("data"):
        out.append(f"data content: sha1 {str(old.get('data'))[:12] or '(none)'} -> {str(new.get('data'))[:12] or '(none)'}")
    if old.get("code") != new.get("code"):
        out.append(_code_change(old.get("code"), new.get("code")))
    return out


def text_sha1(text: str) -> str:
    return hashlib.sha1(text.encode()).hexdigest()


def edited_metrics(folder: Path) -> str:
    """Why the folder's ``metrics.json`` is not the one its job wrote (its sha1 differs from the one
    the job recorded in ``fingerprint.json``), or ``""``. Jobs of older versions recorded none."""
    from .ledger import read_ledger

    folder = Path(folder)
    recorded = (read_ledger(folder / "fingerprint.json", {}) or {}).get("metrics_sha1")
    if not recorded or not (folder / "metrics.json").exists():
        return ""
    now = text_sha1((folder / "metrics.json").read_text())
    return "" if now == recorded else (f"metrics.json was changed since its job wrote it (sha1 {recorded[:12]} "
                                       f"recorded, {now[:12]} now)")


def _trained_anything(folder: Path) -> bool:
    """Whether a job folder holds a checkpoint or a training state (every kind saves ``.pt`` files)."""
    return any(folder.rglob("*.pt"))


def _code_change(old, new) -> str:
    """One line on what differs between two code records (:func:`code`) or version strings."""
    def version(c) -> str:
        if isinstance(c, dict):
            return f"{c.get('version')} ({len(c.get('modules', {}))} modules)"
        return f"{c} (the whole package: recorded by an older version of carfollow)" if c else "(none)"

    of = (new if isinstance(new, dict) else old if isinstance(old, dict) else {}).get("of")
    line = f"code{f' of {of}' if of else ' version'}: {version(old)} -> {version(new)}"
    if isinstance(old, dict) and isinstance(new, dict):
        a, b = old.get("modules", {}), new.get("modules", {})
        files = ([f"{f} changed" for f in sorted(a.keys() & b.keys()) if a[f] != b[f]]
                 + [f"{f} added" for f in sorted(b.keys() - a.keys())]
                 + [f"{f} no longer imported" for f in sorted(a.keys() - b.keys())])
        if files:
            line += f"; {', '.join(files[:8])}{f' and {len(files) - 8} more' if len(files) > 8 else ''}"
    return line


def changed_job(folder: Path, fp: dict, redo: bool = False) -> bool:
    """Whether a job folder holds results (``metrics.json``) or an interrupted run
    (``fingerprint.json``, written when a job starts) of other inputs than ``fp``, or a
    ``metrics.json`` edited since its job wrote it. Those are refused with an error naming what
    changed, or, with ``redo``, logged and True returned (the caller starts afresh). An
    interrupted run that saved no model or training state has nothing to protect: True (start
    afresh), logged. False when they match or the folder holds neither."""
    from .ledger import read_ledger

    folder = Path(folder)
    metrics_path, started_path = folder / "metrics.json", folder / "fingerprint.json"
    if metrics_path.exists():
        what, old = "finished", (read_ledger(metrics_path, {}) or {}).get("fingerprint")
    elif started_path.exists():
        what, old = "started (and interrupted)", read_ledger(started_path, {})
    else:
        return False
    diff = changes(old, fp)
    edited = edited_metrics(folder) if metrics_path.exists() else ""
    if edited:
        diff.append(edited)
    if not diff:
        return False
    lines = "\n  ".join(diff)
    if what != "finished" and not _trained_anything(folder):
        log.info("%s: started with other inputs, but saved no model or training state: starting afresh:\n  %s",
                 folder, lines)
        return True
    if not redo:
        raise JobRefused(f"{folder}: this job was {what} with other inputs; what changed:\n  {lines}\n"
                         "Rerun with force=true to redo it (its results are replaced), or choose another "
                         "paths.root to keep both.")
    log.info("%s: %s with other inputs, redoing it:\n  %s", folder, what, lines)
    return True
