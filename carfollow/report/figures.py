"""The paper's figures, drawn from a results dict and the dataset (PNG, matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..analysis import seeds as S
from ..data.dataset import Dataset, Period
from ..models.registry import label as model_label
from ..pipeline.validation import rollout_periods

COLORS = {"observed": "#1f77b4", "ddpg_vrt": "#d62728", "idm": "#2ca02c", "rnn": "#9467bd"}


def label(model: str) -> str:
    """The report's name of a model (its kind's :attr:`~carfollow.models.ModelKind.labels`)."""
    return model_label(model)


def _interval(results: dict, model: str, level: str, metric: str) -> tuple[float, float, float]:
    """Mean and 95 % CI (from the comparison stage) of a model's errors; mean ± sd when absent."""
    c = (results.get("comparison") or {}).get("ci", {}).get(model, {}).get(f"{level}_{metric}")
    if c and c.get("mean") is not None:
        return c["mean"], c["low"], c["high"]
    d = results["models"].get(model, {}).get(f"{level}_mean", {}).get(metric, {})
    m, sd = d.get("mean", np.nan), d.get("std", np.nan)
    return m, max(m - sd, 0.0), m + sd


#: Figure 7's axis stops at the errors of the models up to this RMSPE (a diverged model, or zero
#: acceleration, would flatten every other bar); values above it are printed or named instead.
SANE_RMSPE = 1.0
FLOOR_STYLE = {"oracle_noise_free": ("#2ca02c", "-"), "oracle": ("#2ca02c", "--"),
               "memoryless_oracle_noise_free": ("#9467bd", "-"), "memoryless_oracle": ("#9467bd", ":"),
               "zero_acceleration": ("grey", "-.")}


def _seed_range(r: dict, metric: str) -> tuple[float, float, float]:
    """A pooled driver's value over its seeds: mean, lowest, highest."""
    return S.spread(S.pooled_values(r, metric)) or (np.nan,) * 3


def floor_label(name: str, mean: float, pooled: bool) -> str:
    """Legend text of a reference row in Figure 7; a value above ``SANE_RMSPE`` is off the axis,
    so the legend says so instead of the line vanishing unnamed."""
    return f"{name}{'' if pooled else ' (intra)'} {mean:.3f}" + (" (off scale)" if mean > SANE_RMSPE else "")


def fig7_errors(results: dict, path: Path) -> Path:
    """Mean and 95 % bootstrap interval over drivers of intra- and inter-driver validation errors
    (inter: the two-way bootstrap over drivers), with the reference rows (the generator's law noise
    off and noisy, with and without its reaction delay; zero acceleration) as horizontal lines. On
    pooled data (one driver, no inter-driver validation) one bar per model: the pooled value, mean
    over the seeds with the lowest and highest seed as whiskers."""
    models = list(results["models"])
    comp = results.get("comparison") or {}
    with_ci = bool(comp.get("ci"))
    pooled = comp.get("unit") == "period"
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.4))
    levels = (("intra", "#4c72b0"),) if pooled else (("intra", "#4c72b0"), ("inter", "#dd8452"))
    width = 0.76 / len(levels)
    x = np.arange(len(models))
    for ax, metric, title in zip(axes, ("spacing_rmspe", "speed_rmspe"), ("(a) Spacing", "(b) Speed")):
        tops = []
        for k, (level, color) in enumerate(levels):
            vals = np.array([_seed_range(results["models"][m], metric) if pooled else
                             _interval(results, m, level, metric) for m in models], dtype=float)
            means, low, high = vals[:, 0], vals[:, 1], vals[:, 2]
            pos = x + (k - (len(levels) - 1) / 2) * width
            err = np.nan_to_num(np.vstack([means - low, high - means]), nan=0.0).clip(min=0.0)
            ax.bar(pos, means, width, yerr=err, capsize=3, color=color, ecolor="black",
                   label="pooled driver" if pooled else "intra-driver" if level == "intra" else "inter-driver")
            tops.append((pos, means, np.where(np.isfinite(high), high, means)))
        floor_tops = []
        for f, r in (results.get("floors") or {}).items():
            if pooled:
                mean = _seed_range(r, metric)[0]
            else:
                mean = _interval(results, f, "intra", metric)[0] if with_ci else r["intra_mean"][metric]["mean"]
            if not np.isfinite(mean):
                continue
            color, ls = FLOOR_STYLE.get(f, ("black", "--"))
            text = floor_label(r["label"], mean, pooled)
            if mean <= SANE_RMSPE:
                ax.axhline(mean, color=color, ls=ls, lw=1.2, label=text)
                floor_tops.append(mean)
            else:  # zero acceleration drifts far off the models' scale: named in the legend, not drawn
                ax.plot([], [], color=color, ls=ls, lw=1.2, label=text)
        # print the value of any bar that leaves the capped axis
        sane = np.concatenate([h for _, _, h in tops] + [np.array(floor_tops)])
        sane = sane[np.isfinite(sane) & (sane <= SANE_RMSPE)]
        top = 1.15 * (sane.max() if len(sane) else 1.0)
        ax.set_ylim(0, top)
        for pos, means, _ in tops:
            for xp, m in zip(pos, means):
                if np.isfinite(m) and m > top:
                    ax.text(xp, top * 0.97, f"{m:.2g}", ha="center", va="top", fontsize=7, rotation=90, color="white")
        ax.set_xticks(x, [label(m) for m in models], rotation=30, ha="right")
        ax.set_ylabel("RMSPE")
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=2, frameon=False)
    if pooled:
        seeds = len(comp.get("seeds") or [None])
        fig.suptitle("Validation errors of the pooled driver (Figure 7)" + (
            f": mean over {seeds} seeds, whiskers from the lowest to the highest seed" if seeds > 1 else ""))
    else:
        what = "95 % bootstrap confidence interval" if with_ci else "standard deviation"
        fig.suptitle(f"Validation errors: mean and {what} over drivers (Figure 7)" + (
            "\nintra: drivers resampled; inter: calibration and target drivers resampled together" if with_ci else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fig9_matrices(results: dict, metric: str, path: Path) -> Path | None:
    models = [m for m in results["models"] if "inter" in results["models"][m]]
    if not models:
        return None
    n = len(models)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.8 * rows), squeeze=False)
    values = np.concatenate([np.asarray(results["models"][m]["inter"][metric]).ravel() for m in models])
    # one colour scale for every model, so panels compare; errors above it saturate (a diverged
    # model would otherwise wash out the rest)
    vmax = float(np.clip(1.5 * np.nanpercentile(values, 75), 1e-3, 1.0))
    for ax, m in zip(axes.ravel(), models):
        mat = np.asarray(results["models"][m]["inter"][metric])
        im = ax.imshow(mat, vmin=0, vmax=vmax, cmap="viridis")
        ax.set_title(f"{label(m)}: mean off-diagonal {results['models'][m]['inter_mean'][metric]['mean']:.3f}")
        ax.set_xlabel("validation driver")
        ax.set_ylabel("calibration driver")
        ticks = np.arange(mat.shape[0])
        ax.set_xticks(ticks, [str(i + 1) for i in ticks], fontsize=7)
        ax.set_yticks(ticks, [str(i + 1) for i in ticks], fontsize=7)
        fig.colorbar(im, ax=ax, fraction=0.046, extend="max")
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    what = "spacing" if metric.startswith("spacing") else "speed"
    fig.suptitle(f"Inter-driver validation RMSPE of {what} for all pairs of drivers (Figure 9; drivers in dataset order)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def pick_periods(periods: list[Period]) -> tuple[Period, Period]:
    """A stable period (steadiest leader) and a dynamic one (widest follower speed range)."""
    stable = min(periods, key=lambda p: float(np.std(p.v_leader)))
    dynamic = max(periods, key=lambda p: float(np.ptp(p.v_follower)) + (5.0 if p.v_follower.min() < 1 else 0))
    return stable, dynamic


def fig8_trajectories(results: dict, ds: Dataset, driver: str, models: list[str], path: Path) -> Path | None:
    models = [m for m in models if m in results["models"] and driver in results["models"][m]["checkpoints"]]
    val = ds.select(driver, split="validation").periods
    if not val or not models:
        return None
    chosen = pick_periods(val)
    sims = {m: rollout_periods(results["models"][m]["checkpoints"][driver], chosen) for m in models}
    fig, axes = plt.subplots(3, 2, figsize=(12, 8.5), sharex="col")
    for col, (p, title) in enumerate(zip(chosen, ("(a) Stable following", "(b) Dynamic following"))):
        t = np.arange(len(p)) * ds.dt
        n = len(p)
        pos_obs = np.concatenate([[0], np.cumsum((p.v_follower[1:] + p.v_follower[:-1]) / 2 * ds.dt)])
        axes[0, col].plot(t, pos_obs, color=COLORS["observed"], lw=2.2, label="observed")
        axes[1, col].plot(t, p.spacing, color=COLORS["observed"], lw=2.2, label="observed")
        axes[2, col].plot(t, p.v_follower, color=COLORS["observed"], lw=2.2, label="observed")
        for m in models:
            v = sims[m]["speed"][col, :n]
            s = sims[m]["spacing"][col, :n]
            pos = np.concatenate([[0], np.cumsum((v[1:] + v[:-1]) / 2 * ds.dt)])
            kw = {"color": COLORS.get(m), "lw": 1.4, "label": label(m)}
            axes[0, col].plot(t, pos, **kw)
            axes[1, col].plot(t, s, **kw)
            axes[2, col].plot(t, v, **kw)
        axes[0, col].set_title(f"{title}: driver {driver}, period {p.period}")
        axes[0, col].set_ylabel("position (m)")
        axes[1, col].set_ylabel("spacing (m)")
        axes[2, col].set_ylabel("speed (m/s)")
        axes[2, col].set_xlabel("time (s)")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend()
    fig.suptitle("Observed and simulated car following on validation periods (Figure 8)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig6_training(payload: dict, driver: str, model: str, path: Path) -> Path | None:
    """Reward and error curves of one driver's DDPG training (Figure 6), from its checkpoint."""
    history = payload.get("history") if payload else None
    if not history:
        return None
    ep = np.array([h["episode"] for h in history])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].plot(ep, [h["reward_mean"] for h in history], color="#4c72b0")
    axes[0].set_ylabel("mean reward per step")
    axes[0].set_title(f"{label(model)}, driver {driver}: reward")
    shown = []
    for split, color in (("calibration", "#4c72b0"), ("validation", "#dd8452")):
        vals = np.array([h.get(split, {}).get("spacing_rmspe", np.nan) for h in history], dtype=float)
        axes[1].plot(ep, vals, label=f"{split} spacing RMSPE", color=color)
        shown.append(vals)
    zero = (payload.get("reference") or {}).get("zero", {}).get("validation")
    if zero:
        axes[1].axhline(zero["spacing_rmspe"], color="grey", ls=":", lw=1, label="zero acceleration (validation)")
    chosen = (payload.get("selection") or {}).get("episode")
    if chosen:
        axes[1].axvline(chosen, color="grey", ls="--", lw=1, label=f"kept ({payload['selection']['rule']} rule)")
    shown = np.concatenate(shown)
    shown = shown[np.isfinite(shown) & (shown > 0)]
    # one early episode that drove into its leader (RMSPE ~100) would flatten every other point to 0
    log = shown.size and shown.max() > 20 * shown.min()
    if log:
        axes[1].set_yscale("log")
    axes[1].set_ylabel("spacing RMSPE" + (" (log scale)" if log else ""))
    axes[1].set_title("errors")
    axes[1].legend(fontsize=8)
    for ax in axes:
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
    fig.suptitle("Reward and error curves during training (Figure 6)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fig10_adaptivity(adapt: dict, path: Path) -> Path | None:
    """Spacing and speed error per retraining episode, source driver x target driver (Figure 10)."""
    runs = adapt.get("runs") if adapt else None
    if not runs:
        return None
    sources = list(dict.fromkeys(r["source"] for r in runs))
    n_targets = max(sum(r["source"] == s for r in runs) for s in sources)
    fig, axes = plt.subplots(len(sources), n_targets, figsize=(3.6 * n_targets, 2.8 * len(sources)), squeeze=False)
    for i, s in enumerate(sources):
        for j, r in enumerate([r for r in runs if r["source"] == s]):
            ax = axes[i, j]
            ep = np.arange(len(r["spacing_rmspe"]))
            ax.plot(ep, r["spacing_rmspe"], label="spacing", color="#4c72b0")
            ax.plot(ep, r["speed_rmspe"], label="speed", color="#dd8452")
            ax.set_title(f"{s} -> {r['target']}" + (" (self)" if r["target"] == s else ""), fontsize=9)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(f"model of {s}\nRMSPE")
            if i == len(sources) - 1:
                ax.set_xlabel("retraining episode")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Errors on the target driver's periods during retraining (Figure 10; episode 0 = before)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
