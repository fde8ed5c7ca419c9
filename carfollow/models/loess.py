"""Loess car-following model (paper appendix A, after Papathanasopoulou & Antoniou).

The follower's acceleration is a locally weighted linear regression on (relative speed, gap,
speed): for a query x, the ``span`` fraction of the calibration samples nearest to x (Euclidean
distance on the predictors, each divided by its 10%-trimmed standard deviation: scikit-misc's
``normalize=True``, the R default) is fitted by weighted least squares with tricube weights
(Eq. A.2-A.4). The regression is ``skmisc.loess`` (the netlib/R ``loess``), whose default
``surface='interpolate'`` evaluates the local fits on a kd-tree's vertices and blends them.

A rollout asks for ~10^4 predictions per 0.1 s step, far too many for loess itself, so the fit is
tabulated once on a regular grid over the calibration data's range of (relative speed, gap, speed)
and the policy interpolates it trilinearly in torch (``grid_sample``). Queries outside that range
are clamped to the grid's edge (loess itself refuses to extrapolate). The checkpoint is the grid
and its axes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..data.dataset import forward_difference
from ..data.validate import DataError
from .checkpoint import save_checkpoint
from .registry import FitTask, ModelKind, driver_seed, register

log = logging.getLogger(__name__)

#: Grid axis order (the paper's predictor order, A.1).
AXES = ("rel_speed", "spacing", "speed")
#: Column of each axis in the simulator's (speed, rel_speed, spacing) state.
STATE_COLUMN = {"speed": 0, "rel_speed": 1, "spacing": 2}


@dataclass
class LoessConfig:
    kind: str = "loess"
    """Model kind (fixed)."""
    name: str = "loess"
    """Label used in reports and output folders."""
    span: float = 0.4
    """Fraction of the samples in each local fit (paper: 0.4)."""
    degree: int = 1
    """Local polynomial degree (paper: 1, local linear)."""
    normalize: bool = True
    """Scale each predictor by its 10%-trimmed standard deviation before distances (scikit-misc and R
    default; without it the gap in metres would dominate the distance)."""
    surface: str = "interpolate"
    """``interpolate`` (kd-tree + blending, the R default) or ``direct`` (an exact local fit per
    grid point: slower, for checking)."""
    target: str = "auto"
    """Response: ``auto`` = recorded acceleration where the data has one, else the speed's forward
    difference; ``derived`` = always the forward difference (what Eq. 3 integrates)."""
    max_samples: int = 0
    """Fit on at most this many samples, drawn at random from the driver's calibration samples
    (0: all); the draw is fixed per driver (seed 0), so the fit does not depend on the job seed."""
    grid: list[int] = field(default_factory=lambda: [61, 121, 61])
    """Grid points along (relative speed, gap, speed), spanning the calibration data's range."""
    clamp_to_observed: bool = True
    """Clip tabulated accelerations to the range observed in the calibration data (local linear
    fits can overshoot in sparse corners of the grid)."""


class GridPolicy:
    """Trilinear interpolation of M tabulated acceleration fields.

    ``values`` is ``(M, n_dv, n_S, n_v)``; ``lower``/``upper`` are ``(M, 3)`` axis ranges in
    :data:`AXES` order. States outside the range are clamped to the grid's edge.
    """

    history = 1

    def __init__(self, values: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor):
        if values.dim() != 4 or lower.shape != (values.shape[0], 3) or upper.shape != lower.shape:
            raise ValueError(f"grid must be (M, n_dv, n_S, n_v) with (M, 3) bounds, got {tuple(values.shape)}, "
                             f"{tuple(lower.shape)}, {tuple(upper.shape)}")
        if not (upper > lower).all():
            raise ValueError("grid upper bounds must exceed lower bounds")
        self.values = values
        self.lower, self.upper = lower, upper
        # grid_sample's 5-D input is (N, C, D, H, W) and its coordinates are (x=W, y=H, z=D):
        # with D = rel_speed, H = spacing, W = speed, a state's coordinates are (speed, spacing, rel_speed).
        self._volume = values.unsqueeze(1)
        self._order = [STATE_COLUMN[a] for a in reversed(AXES)]
        self._lo = lower[:, list(reversed(range(3)))].view(-1, 1, 1, 1, 3)
        self._scale = (2.0 / (upper - lower))[:, list(reversed(range(3)))].view(-1, 1, 1, 1, 3)

    @property
    def n_models(self) -> int:
        return self.values.shape[0]

    def initial_memory(self, batch_shape, like):
        if batch_shape[0] != self.n_models:
            raise ValueError(f"policy holds {self.n_models} grids but the simulator has M={batch_shape[0]}")

    def predict(self, states: torch.Tensor) -> torch.Tensor:
        """Acceleration at states ``(M, N, 3)`` (speed, rel_speed, spacing) -> ``(M, N)``."""
        M, N = states.shape[:2]
        dtype = self.values.dtype
        xyz = states[..., self._order].to(dtype).view(M, 1, 1, N, 3)
        coords = ((xyz - self._lo) * self._scale - 1.0).clamp_(-1.0, 1.0)
        out = F.grid_sample(self._volume, coords, mode="bilinear", padding_mode="border", align_corners=True)
        return out.view(M, N)

    def act(self, states: torch.Tensor, memory):
        return self.predict(states[..., -1, :]).to(states.dtype), None


def samples(periods, target: str) -> tuple[np.ndarray, np.ndarray]:
    """Predictors ``(N, 3)`` in :data:`AXES` order and accelerations ``(N,)``, all steps but each
    period's last (whose action never moves the simulated follower)."""
    if target not in ("auto", "derived"):
        raise ValueError(f"loess.target must be 'auto' or 'derived', got {target!r}")
    xs, ys = [], []
    for p in periods:
        if len(p) < 2:
            continue
        acc = p.acceleration() if target == "auto" else forward_difference(p.v_follower)
        xs.append(np.stack([p.rel_speed, p.spacing, p.v_follower], axis=1)[:-1])
        ys.append(np.asarray(acc, dtype=float)[:-1])
    if not xs:
        raise ValueError("no samples: every period is shorter than 2 steps")
    return np.concatenate(xs), np.concatenate(ys)


@lru_cache(maxsize=1)
def column_major_inputs() -> bool:
    """Whether skmisc.loess must be handed its (n, p) predictors as a column-major buffer.

    scikit-misc 0.5.3 passes the C-ordered (n, p) array to the netlib Fortran code, which reads
    it column-major, so multivariate fits silently scramble the predictors (has2k1/scikit-misc
    issue #38). Probed once on a linear surface, which local linear loess reproduces exactly in
    the right layout, so that a fixed scikit-misc is used as documented.
    """
    from skmisc.loess import loess

    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(-5, 5, 400), rng.uniform(0, 40, 400), rng.uniform(0, 15, 400)], axis=1)
    y = 0.5 * x[:, 0] - 0.02 * x[:, 1] + 0.1 * x[:, 2]
    for column_major in (False, True):
        model = loess(_layout(x, column_major), y, span=0.5, degree=1)
        model.fit()
        if np.abs(model.outputs.fitted_residuals).max() < 1e-6:
            return column_major
    raise RuntimeError("skmisc.loess reproduces a linear surface in neither memory layout")


def _layout(x: np.ndarray, column_major: bool) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return np.ascontiguousarray(x.T).reshape(x.shape) if column_major else np.ascontiguousarray(x)


class Loess:
    """skmisc.loess with predictors in the documented (n, p) layout, whatever the wrapper expects."""

    def __init__(self, x: np.ndarray, y: np.ndarray, cfg: LoessConfig):
        from skmisc.loess import loess

        if not 0.0 < cfg.span <= 1.0 or cfg.degree not in (1, 2) or cfg.surface not in ("interpolate", "direct"):
            raise ValueError(f"loess: span in (0, 1], degree 1 or 2, surface interpolate/direct; got "
                             f"span={cfg.span}, degree={cfg.degree}, surface={cfg.surface!r}")
        self.column_major = column_major_inputs()
        self.model = loess(_layout(x, self.column_major), np.asarray(y, dtype=float), span=cfg.span,
                           degree=cfg.degree, family="gaussian", normalize=cfg.normalize, surface=cfg.surface)
        self.model.fit()

    @property
    def enp(self) -> float:
        return float(self.model.outputs.enp)

    def predict(self, points: np.ndarray) -> np.ndarray:
        # skmisc allocates an (n_samples x n_points) matrix per call (its int size overflows past
        # 2^31 elements): query in chunks that keep it near 100 MB.
        chunk = max(1, 12_500_000 // self.model.inputs.n)
        out = np.empty(len(points))
        for i in range(0, len(points), chunk):
            out[i:i + chunk] = self.model.predict(_layout(points[i:i + chunk], self.column_major)).values
        return out


def grid_axes(x: np.ndarray, sizes) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Axis ranges (a hair inside the data's, so that no grid point is an extrapolation, which the
    interpolated surface refuses) and their points."""
    if len(sizes) != 3 or min(sizes) < 2:
        raise ValueError(f"loess.grid needs 3 sizes of at least 2, got {list(sizes)}")
    lo, hi = x.min(axis=0), x.max(axis=0)
    if not (hi > lo).all():
        raise ValueError(f"loess: a predictor is constant over the calibration data (range {lo} .. {hi})")
    pad = 1e-6 * (hi - lo)
    lo, hi = lo + pad, hi - pad
    return lo, hi, [np.linspace(a, b, n) for a, b, n in zip(lo, hi, sizes)]


def tabulate(model: Loess, x: np.ndarray, y: np.ndarray, cfg: LoessConfig):
    """The grid of loess predictions ``(n_dv, n_S, n_v)`` and its axis ranges."""
    lo, hi, axes = grid_axes(x, cfg.grid)
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = model.predict(mesh).reshape(*cfg.grid)
    if not np.isfinite(values).all():
        raise ValueError("loess produced non-finite predictions on the grid")
    if cfg.clamp_to_observed:
        values = np.clip(values, y.min(), y.max())
    return values, lo, hi


def fit(task: FitTask):
    cfg: LoessConfig = task.model
    out, todo = task.pending()
    for driver, periods in tqdm(list(zip(todo, task.calibration_periods(todo))), desc=cfg.name, unit="driver",
                                disable=not task.progress, leave=False):
        x, y = samples(periods, cfg.target)
        if cfg.max_samples and len(x) > cfg.max_samples:
            # fixed per driver, not per seed: the fit is then seed-free and a run with several
            # seeds fits Loess once (ModelKind.uses_seed)
            keep = np.random.default_rng(driver_seed(0, driver)).choice(len(x), cfg.max_samples, replace=False)
            x, y = x[np.sort(keep)], y[np.sort(keep)]
        try:
            model = Loess(x, y, cfg)
        except ValueError as e:  # scikit-misc's own words ("Extrapolation not allowed with blending", ...)
            if "span in (0, 1]" in str(e):
                raise
            why = str(e)[2:-1] if str(e)[:2] in ("b'", 'b"') else str(e)  # skmisc raises bytes
            spread = ", ".join(f"{a} {np.ptp(x[:, i]):.3g}" for i, a in enumerate(AXES))
            raise DataError(f"{task.data.source}: loess cannot fit driver {driver!r} ({len(x)} samples; range of "
                            f"{spread}): {why}. Its calibration data are too "
                            "degenerate for a local regression on (relative speed, gap, speed), e.g. a constant gap "
                            "or relative speed; check the data, or fit another kind") from None
        values, lo, hi = tabulate(model, x, y, cfg)
        log.info("%s %s: loess on %d samples, grid %s", cfg.name, driver, len(x), "x".join(map(str, cfg.grid)))
        state = {"values": torch.as_tensor(values, dtype=torch.float32)[None],
                 "lower": torch.as_tensor(lo, dtype=torch.float64)[None],
                 "upper": torch.as_tensor(hi, dtype=torch.float64)[None], "axes": list(AXES)}
        out[driver] = save_checkpoint(task.checkpoint_path(driver), "loess", state, task.config_yaml, owner=task.owner(driver),
                                      samples=len(x),
                                      enp=model.enp)
    return out


def load(payload: dict) -> GridPolicy:
    s = payload["state"]
    if list(s["axes"]) != list(AXES):
        raise ValueError(f"loess checkpoint axes {s['axes']} differ from {list(AXES)}")
    return GridPolicy(s["values"], s["lower"].to(s["values"].dtype), s["upper"].to(s["values"].dtype))


def stack(policies: list[GridPolicy]) -> GridPolicy | None:
    first = policies[0]
    if len({tuple(p.values.shape) for p in policies}) != 1 or first.n_models != 1:
        return None
    return GridPolicy(torch.cat([p.values for p in policies]), torch.cat([p.lower for p in policies]),
                      torch.cat([p.upper for p in policies]))


KIND = register(ModelKind("loess", LoessConfig, fit, load,
                          required=("state.values", "state.lower", "state.upper", "state.axes"), uses_seed=False,
                          labels={"loess": "Loess"}, models=("loess",), batched=False, policy=GridPolicy, stack=stack))
