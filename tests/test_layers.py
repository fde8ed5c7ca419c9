"""The package's import graph: no circle, and no module importing one of a higher layer.

Read statically with :func:`carfollow.fingerprint.closure`'s import reader (every ``import`` and
``from ... import``, those inside functions included), so a lazy import inside a function counts
as much as one at the top. The layers, lowest first (docs/architecture.md "Layers"):

0. base: errors, runtime, ledger, progress, fingerprint, the package ``__init__``;
1. data: carfollow.data, carfollow.stats (the dataset's descriptive statistics);
2. sim: the open-loop simulator, metrics and scoring (carfollow.sim);
3. models: carfollow.models (the kinds, their registry, checkpoints, stacking);
4. config: carfollow.config (the Hydra schemas, each kind's among them);
5. closed loop: carfollow.sim.chain (stacks the policies of every kind, so above the models);
6. analysis: carfollow.analysis (uncertainty, seeds, the comparison statistics);
   synthetic data: ``data_synth`` (outside the package; it builds on data and sim, so only the
   pipeline and what is above it may call it);
7. pipeline: carfollow.pipeline (the stages: data source, sweeps, validation, floors, adaptivity);
8. report: carfollow.report (figures, REPORT.md) except its traffic section;
9. traffic: carfollow.traffic, carfollow.report.traffic (TRAFFIC.md), carfollow.sumo;
10. entry points: carfollow.train, carfollow.reproduce, carfollow.describe, carfollow.makespan and
    the ``__main__`` modules.

Within one layer a module may import another (without a circle).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from carfollow import fingerprint

LAYERS = [
    ("base", ["carfollow", "carfollow.errors", "carfollow.runtime", "carfollow.ledger", "carfollow.progress",
              "carfollow.fingerprint"]),
    ("data", ["carfollow.data", "carfollow.stats"]),
    ("sim", ["carfollow.sim"]),
    ("models", ["carfollow.models"]),
    ("config", ["carfollow.config"]),
    ("closed loop", ["carfollow.sim.chain"]),
    ("analysis", ["carfollow.analysis"]),
    ("synthetic data", ["data_synth"]),
    ("pipeline", ["carfollow.pipeline"]),
    ("report", ["carfollow.report"]),
    ("traffic", ["carfollow.traffic", "carfollow.report.traffic", "carfollow.sumo"]),
    ("entry points", ["carfollow.train", "carfollow.reproduce", "carfollow.describe", "carfollow.makespan",
                      "carfollow.traffic.__main__", "carfollow.sumo.__main__"]),
]


def layer_of(module: str) -> int:
    """The layer of the longest prefix that names ``module`` or a package holding it."""
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    if rank is None:
        raise AssertionError(f"{module}: in no layer of tests/test_layers.py LAYERS; add it there")
    return rank


def modules() -> list[str]:
    root = fingerprint.PACKAGE
    out = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        out.append(".".join(["carfollow", *parts]))
    return out


def imports(module: str) -> set[str]:
    """The package modules ``module`` imports itself (not its parent packages: Python runs those
    first, but an import of ``a.b.c`` is an arrow to ``a.b.c`` only)."""
    path = fingerprint._module_file(module, fingerprint.PACKAGE)
    st = path.stat()
    out = set()
    for target, *names in fingerprint._imported_names(str(path), module, st.st_size, st.st_mtime_ns):
        # ``from pkg import submodule`` is an arrow to the submodule; ``from pkg import name``, to pkg
        subs = {f"{target}.{n}" for n in names if fingerprint._module_file(f"{target}.{n}", fingerprint.PACKAGE)}
        if subs:
            out |= subs
        elif fingerprint._module_file(target, fingerprint.PACKAGE) is not None:
            out.add(target)
        if target.split(".")[0] == "data_synth":
            out.add("data_synth")
    # ``from . import x`` inside a package names the package itself as the target: not an arrow
    out.discard(module)
    return out


def graph() -> dict[str, set[str]]:
    return {m: imports(m) for m in modules()}


def test_data_synth_is_seen():
    """The reader sees an import of the generator (the floors stage reads its drivers)."""
    assert "data_synth" in imports("carfollow.pipeline.floors")


def test_every_module_has_a_layer():
    for m in modules():
        layer_of(m)


def test_no_import_reaches_up_a_layer():
    up = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {t} ({LAYERS[layer_of(t)][0]})"
          for m, targets in graph().items() for t in sorted(targets) if layer_of(t) > layer_of(m)]
    assert not up, "imports from a lower layer to a higher one:\n" + "\n".join(up)


def test_no_import_circle():
    g = graph()
    state: dict[str, int] = {}  # 1: on the path, 2: done
    circles = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(g.get(m, ())):
            # a package's __init__ importing its own submodules (re-exports) is no circle of files
            if t.startswith(m + "."):
                continue
            if state.get(t) == 1:
                circles.append(" -> ".join(path[path.index(t):] + [t]) if t in path else f"{m} -> {t}")
            elif t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_the_checker_sees_a_lazy_upward_import(tmp_path, monkeypatch):
    """The checker must fail on an upward import hidden inside a function, as the old
    data/source.py's (a data module reaching for the pipeline) would be."""
    pkg = tmp_path / "carfollow"
    (pkg / "data").mkdir(parents=True)
    (pkg / "pipeline").mkdir()
    for f in ("__init__.py", "data/__init__.py", "pipeline/__init__.py", "pipeline/source.py"):
        (pkg / f).write_text("")
    (pkg / "data" / "low.py").write_text("def f():\n    from ..pipeline import source\n")
    monkeypatch.setattr(fingerprint, "PACKAGE", Path(pkg))
    assert imports("carfollow.data.low") == {"carfollow.pipeline.source"}
    with pytest.raises(AssertionError, match="carfollow.data.low .data. imports carfollow.pipeline.source"):
        test_no_import_reaches_up_a_layer()
