"""Car-following models. Each is a policy the simulator rolls out; see :mod:`.registry`."""

from .checkpoint import load_checkpoint, save_checkpoint
from .registry import KINDS, FitTask, ModelKind, all_kinds, driver_seed, get_kind, load_policy, register

#: The entry point group where another package adds its own kinds: each entry point names a module
#: (imported: it registers its kind, as the built-in ones do) or a :class:`ModelKind` (registered).
ENTRY_POINTS = "carfollow.models"

#: Built-in model modules, in report order.
BUILTIN = ["zero", "ddpg", "idm", "rnn", "loess", "nna"]

_loaded = False


def load_all() -> None:
    """Import every built-in model module, and every ``carfollow.models`` entry point, so that
    each registers its kind."""
    global _loaded
    import importlib
    from importlib.metadata import entry_points

    for name in BUILTIN:
        importlib.import_module(f"{__name__}.{name}")
    if _loaded:
        return
    _loaded = True
    for ep in entry_points(group=ENTRY_POINTS):
        try:
            got = ep.load()
        except Exception as e:  # noqa: BLE001 - a broken plug-in is named, not a bare traceback
            _loaded = False
            raise ImportError(f"entry point {ep.name} = {ep.value} (group {ENTRY_POINTS}) does not load: {e}") from e
        if isinstance(got, ModelKind):
            register(got)


__all__ = [
    "BUILTIN",
    "ENTRY_POINTS",
    "KINDS",
    "FitTask",
    "ModelKind",
    "all_kinds",
    "driver_seed",
    "get_kind",
    "load_all",
    "load_checkpoint",
    "load_policy",
    "register",
    "save_checkpoint",
]
