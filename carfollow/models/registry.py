"""How a model kind plugs into the package: its config schema, how it is fitted, how it loads.

Every kind (``ddpg``, ``idm``, ``nna``, ``rnn``, ``loess``, ``zero``) registers one
:class:`ModelKind`, which also says what the pipeline needs to know of it (its report labels,
whether one job fits all drivers, its reaction-time variants, how its policies stack in closed
loop, which extra results it adds, whether adaptivity applies). The training entry point, the
sweeps, the analysis and the report only ask this registry, never test a kind's name or a
policy's class, so adding a model means adding one module (and a conf/model YAML). Kinds are
found in the built-in modules (:data:`carfollow.models.BUILTIN`) and in the ``carfollow.models``
entry point group of any installed package (docs/architecture.md "Adding a model kind").
"""

from __future__ import annotations

import hashlib
import logging
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..data.dataset import Dataset
from ..data.validate import DataError
from ..sim.simulator import Policy
from .selection import DEFAULT_HOLDOUT, selection_split

log = logging.getLogger(__name__)


@dataclass
class FitTask:
    """Everything a fitter needs: the model config, the data, and where to write."""

    model: Any
    """The model's config dataclass (resolved)."""
    data: Dataset
    """The selected drivers' periods, both splits; fitters calibrate on ``split == 'calibration'``."""
    drivers: list[str]
    """Driver ids to fit, one model each."""
    seed: int
    """Base seed; driver ``i`` of the job uses a stream derived from ``(seed, driver)``."""
    out_dir: Path
    """Job output folder: checkpoints go to ``out_dir / 'models' / f'{driver}.pt'``."""
    log_dir: Path
    """TensorBoard folder for this job (one sub-folder per driver)."""
    config_yaml: str = ""
    """The job's resolved config, stored in checkpoints and TensorBoard."""
    force: bool = False
    """Refit even when a finished checkpoint exists."""
    progress: bool = True
    """Show progress bars."""
    extra: dict = field(default_factory=dict)
    selection_holdout: float = DEFAULT_HOLDOUT
    """Share of each driver's calibration periods held out for selection and early stopping, the
    same for every kind of a run (:mod:`carfollow.models.selection`); 0 holds out nothing."""
    device: str = "cpu"
    """Torch device the fit computes on (``TrainConfig.device``: ``cpu``, ``cuda``, ``cuda:N``;
    checked by :func:`carfollow.runtime.resolve_device` before the job starts). Kinds with a
    device path (DDPG, NNa, RNN, IDM's GA rollouts) build their tensors there; the others (Loess,
    zero) ignore it. Random streams stay CPU generators whatever the device, and checkpoints are
    written as CPU tensors, so a model fitted on a GPU loads anywhere."""
    job: str = ""
    """The job's fingerprint key (:func:`carfollow.fingerprint.key`), recorded in every checkpoint
    it writes; empty for fits outside a ``carfollow.train`` job (then only kind, model, driver
    and seed are checked)."""

    def __post_init__(self):
        check_file_names(self.drivers, self.data.source)

    def checkpoint_path(self, driver: str) -> Path:
        return self.out_dir / "models" / f"{safe_name(driver)}.pt"

    def owner(self, driver: str) -> dict:
        """What a checkpoint of ``driver`` written by this task records as its owner."""
        return {"kind": self.model.kind, "model": self.model.name, "driver": str(driver), "seed": int(self.seed),
                "job": self.job}

    def check_own(self, driver: str, path: Path) -> None:
        """``path`` (an existing checkpoint) must be this task's own for ``driver``."""
        from .checkpoint import check_owner, load_checkpoint

        check_owner(load_checkpoint(path), self.owner(driver), path)

    def pending(self) -> tuple[dict[str, Path], list[str]]:
        """Drivers already fitted (checkpoint exists, not ``force``; it must be this task's own) and
        those still to fit."""
        done, todo = {}, []
        for driver in self.drivers:
            path = self.checkpoint_path(driver)
            if path.exists() and not self.force:
                self.check_own(driver, path)
                log.info("%s: checkpoint %s exists, skipping (force=true to refit)", driver, path)
                done[driver] = path
            else:
                todo.append(driver)
        return done, todo

    def calibration_periods(self, drivers: list[str]) -> list[list]:
        """Each driver's calibration periods; a driver without any is an error."""
        groups = [self.data.select(d, split="calibration").periods for d in drivers]
        for d, g in zip(drivers, groups):
            if not g:
                raise ValueError(f"{self.data.source}: driver {d!r} has no calibration periods")
        return groups


    def selection_split(self, driver: str) -> tuple[list, list]:
        """The driver's (periods to fit on, held-out selection slice), for kinds that select or
        stop early; a driver without calibration periods is an error."""
        return selection_split(self.calibration_periods([driver])[0], self.selection_holdout)


def driver_seed(seed: int, driver: str) -> int:
    """A seed for one driver's model that depends on the job seed and the driver id only.

    Never on the driver's position in a batch: fitting a driver alone or with 19 others must
    draw the same random numbers.
    """
    return (int(seed) * 1_000_003 + zlib.crc32(str(driver).encode())) % (2**31 - 1)


def safe_name(driver: str) -> str:
    """The file name of a driver id, one to one: an id of plain characters (ASCII letters, digits,
    ``-_.``, not starting with a dot, at most 64) is its own name; any other gets its unsafe
    characters replaced and 8 hex digits of the id's sha1 appended (ids ``x/1`` and ``x_1`` give
    ``x_1-<hash>`` and ``x_1``), so two ids never share a checkpoint."""
    s = str(driver)
    plain = "".join(c if (c.isascii() and c.isalnum()) or c in "-_." else "_" for c in s)
    if plain == s and s and not s.startswith(".") and len(s) <= 64:
        return s
    return f"{plain.lstrip('.')[:48] or 'id'}-{hashlib.sha1(s.encode()).hexdigest()[:8]}"


def check_file_names(drivers: list[str], source: str = "") -> None:
    """Two driver ids whose file names would clash (on a case-insensitive file system too, as on
    macOS and Windows: ``A`` and ``a``) are an error naming both."""
    seen: dict[str, str] = {}
    for d in drivers:
        name = safe_name(d).casefold()
        if name in seen and seen[name] != str(d):
            raise DataError(f"{source or '<data>'}: driver ids {seen[name]!r} and {str(d)!r} would share the "
                            f"checkpoint file {safe_name(d)}.pt (file names ignore case on some systems); "
                            "rename one of them")
        seen[name] = str(d)


@dataclass(frozen=True)
class ModelKind:
    kind: str
    config: type
    fit: Callable[[FitTask], dict[str, Path]]
    """Fits every driver of the task; returns driver -> checkpoint path."""
    load: Callable[[dict], Policy]
    """Builds a ready policy (M = 1) from a checkpoint dict."""
    required: tuple[str, ...] = ()
    """Dotted keys ``load`` reads (``"state.params"``), checked first so that a foreign or older
    checkpoint gets an error naming the missing ones instead of a bare KeyError."""
    fit_many: Callable[[list[FitTask], Path], list[dict[str, Path]]] | None = None
    """``fit_many(tasks, state_dir)`` fits several tasks that differ only in seed (and output
    folder) in one go, e.g. the DDPG lockstep trainer over drivers x seeds, keeping any shared
    training state under ``state_dir``; each task's result must equal ``fit(task)``'s. None: the
    tasks are fitted one after the other."""
    uses_seed: bool = True
    """False for kinds whose fit does not depend on the seed (Loess, zero): a run with several
    seeds fits them once and reuses the fit for every seed."""
    labels: Mapping[str, str] = field(default_factory=dict)
    """Report names of the kind's model configs (``conf/model/<name>.yaml``'s ``name`` -> label,
    ``{"ddpg_vrt": "DDPGvRT"}``); a model not listed is shown by its name."""
    models: tuple[str, ...] = ()
    """The kind's model configs the paper's run fits by default (``reproduce`` ``models``), in
    report order; () adds none (the kind runs when a profile names its models)."""
    batched: bool = True
    """True: one job fits every driver (``driver=all``, or blocks of ``drivers_per_job``); False:
    one job per driver (IDM, Loess), the default of ``reproduce``'s ``job_per_driver``."""
    episodic: bool = False
    """Fits by episodes (DDPG): its checkpoints hold a per-episode ``history`` (Figure 6)."""
    reaction_time: Mapping[str, str] = field(default_factory=dict)
    """Reaction-time variants and their base model (``{"ddpg_srt": "ddpg_s"}``): when both ran,
    the comparison tests the variant against its base."""
    policy: type | None = None
    """The class of the policies ``load`` returns: how the closed loop finds the kind of a
    policy to :attr:`stack` it."""
    stack: Callable[[Sequence[Policy]], Policy | None] | None = None
    """``stack(policies)``: several one-model policies of this kind (of :attr:`policy`'s class)
    as one policy of M models, or None when they differ in shape or settings
    (:func:`carfollow.models.stacking.stack`; the closed loop then calls each one by one). None:
    never stacked."""
    extra_results: Mapping[str, str] = field(default_factory=dict)
    """Results the validate stage adds to each seed of the kind's models: key -> ``"module:function"``
    taking ``{driver: checkpoint path}`` (DDPG: ``selection``, every model-selection rule's
    validation error). Named, not imported, as they are built with the analysis layer above
    the models."""
    adaptive: bool = False
    """Adaptivity (paper section 6.3: pre-trained agents retrained on other drivers) applies to
    its models (DDPG)."""
    configs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Model configs the kind ships as Hydra ConfigStore nodes ``model/<name>`` (name -> settings
    over the schema's defaults), so that ``model=<name>`` composes in every process without a YAML
    in conf/model/: the way for a kind of another package (docs/architecture.md "Adding a model kind"). The
    built-in kinds' configs are the YAMLs of conf/model/."""
    reference: str | None = None
    """The report's reference row the kind's models stand for (zero: ``zero_acceleration``): a run
    that fits the kind shows it once, as a model."""
    unread: Callable[[Any], Sequence[str]] | None = None
    """``unread(node)``: keys of the kind's schema that the model config ``node`` does not read
    (DDPG: TD3's settings, unless ``algorithm: td3``). A run's kind-wide settings
    (``overrides.<kind>``) skip them for that model (:func:`carfollow.train.model_node`), and a
    run where no model of the kind reads a key it sets is refused before any work
    (:func:`carfollow.reproduce.check_kind_overrides`). None: every model reads every key."""

    @property
    def modules(self) -> list[str]:
        """The modules that define this kind's fit and load: with what they import
        (:func:`carfollow.fingerprint.closure`), the code a fit or a loaded policy runs."""
        return sorted({self.fit.__module__, self.load.__module__})

    def fit_tasks(self, tasks: list[FitTask], state_dir: Path) -> list[dict[str, Path]]:
        """``[fit(t) for t in tasks]``, batched through ``fit_many`` where the kind has one."""
        if self.fit_many is not None and len(tasks) > 1:
            return self.fit_many(tasks, state_dir)
        return [self.fit(t) for t in tasks]


KINDS: dict[str, ModelKind] = {}


def register(kind: ModelKind) -> ModelKind:
    other = KINDS.get(kind.kind)
    if other is not None and other.fit.__module__ != kind.fit.__module__:
        raise ValueError(f"model kind {kind.kind!r} is registered twice: by {other.fit.__module__} and by "
                         f"{kind.fit.__module__}; rename one of them")
    KINDS[kind.kind] = kind
    return kind


def all_kinds() -> list[ModelKind]:
    """Every kind, the built-in ones first (in :data:`~carfollow.models.BUILTIN` order), then the
    entry points'."""
    from . import BUILTIN, load_all

    load_all()
    order = {f"{__package__}.{name}": i for i, name in enumerate(BUILTIN)}
    return sorted(KINDS.values(), key=lambda k: order.get(k.fit.__module__, len(BUILTIN)))  # stable: the rest as registered


def label(model: str) -> str:
    """The report's name of a model config (:attr:`ModelKind.labels`), or the name itself."""
    for kind in all_kinds():
        if model in kind.labels:
            return kind.labels[model]
    return model


def reaction_time_pairs() -> list[tuple[str, str]]:
    """(variant, base) of every kind's reaction-time variants (:attr:`ModelKind.reaction_time`)."""
    return [(rt, base) for kind in all_kinds() for rt, base in kind.reaction_time.items()]


def kind_of_policy(policy) -> ModelKind | None:
    """The kind whose :attr:`ModelKind.policy` is the class of ``policy``, or None."""
    return next((k for k in all_kinds() if k.policy is not None and type(policy) is k.policy), None)


def resolve(ref: str) -> Callable:
    """The function a ``"module:function"`` reference names (:attr:`ModelKind.extra_results`)."""
    import importlib

    module, _, name = ref.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"{ref!r}: no function {name!r} in module {module!r} ({e})") from e


def load_policy(path: str | Path) -> Policy:
    """The ready-to-simulate policy stored in a checkpoint of any model kind."""
    from .checkpoint import load_checkpoint

    return policy_from(load_checkpoint(path), path)


def policy_from(payload: dict, path: str | Path = "") -> Policy:
    """The policy of a checkpoint already loaded (:func:`carfollow.models.checkpoint.load_checkpoint`)."""
    from .checkpoint import require_keys

    kind = get_kind(payload["kind"])
    require_keys(payload, kind.required, path)
    return kind.load(payload)


def get_kind(kind: str) -> ModelKind:
    from . import load_all

    load_all()

    try:
        return KINDS[kind]
    except KeyError:
        raise KeyError(f"unknown model kind {kind!r}; known: {sorted(KINDS)}") from None
