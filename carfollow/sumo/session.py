"""Finding SUMO (the optional ``sumo`` extra) and running one libsumo simulation at a time.

libsumo is SUMO linked into this process: no TraCI socket, so a call costs about a microsecond,
but there is one simulation per process. :func:`simulation` starts it and always closes it.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

from .vtypes import sumo_options

log = logging.getLogger(__name__)

INSTALL_HINT = "install the SUMO extra: `make setup-sumo` (pip install -e '.[sumo]')"


def require_libsumo():
    """The libsumo module, or an ImportError saying how to install it."""
    try:
        # libsumo prints a pyarrow ABI notice on import when pyarrow's version differs from the one
        # it was built against (23 vs the package's 26); its wheel bundles its own Arrow, and the
        # SUMO tests run with both loaded, so the notice goes to the log instead of stdout.
        with contextlib.redirect_stdout(io.StringIO()) as printed:
            import libsumo
    except ImportError as e:
        raise ImportError(f"libsumo is not installed: {INSTALL_HINT}") from e
    if printed.getvalue().strip():
        log.debug("libsumo: %s", printed.getvalue().strip())
    return libsumo


def sumo_binary(name: str) -> str:
    """Path of a SUMO program (``sumo``, ``netconvert``) of the eclipse-sumo wheel or $SUMO_HOME."""
    homes = []
    try:
        import sumo  # the eclipse-sumo wheel

        homes.append(Path(sumo.SUMO_HOME))
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        homes.append(Path(os.environ["SUMO_HOME"]))
    for home in homes:
        if (home / "bin" / name).is_file():
            return str(home / "bin" / name)
    found = shutil.which(name)
    if found:
        return found
    raise FileNotFoundError(f"SUMO's {name} not found (eclipse-sumo wheel, $SUMO_HOME/bin, PATH): {INSTALL_HINT}")


@contextlib.contextmanager
def simulation(net: str | Path, routes: str | Path | None = None, additional: Sequence[str | Path] = (),
               step_length: float = 0.1, extra: Sequence[str] = ()) -> Iterator[object]:
    """A libsumo simulation under :func:`sumo_options` (ballistic update); yields the module."""
    ls = require_libsumo()
    args = ["sumo", "--net-file", str(net), *sumo_options(step_length),
            "--no-step-log", "true", "--duration-log.disable", "true", "--collision.action", "warn",
            "--seed", "0"]
    if routes is not None:
        args += ["--route-files", str(routes)]
    if additional:
        args += ["--additional-files", ",".join(str(a) for a in additional)]
    ls.start([*args, *extra])
    try:
        yield ls
    finally:
        ls.close()
