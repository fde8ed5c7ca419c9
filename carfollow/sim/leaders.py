"""Synthetic leader speed profiles for closed-loop experiments, ``(B, T)`` tensors in m/s.

Each starts at the equilibrium speed ``v`` and holds it for ``start`` seconds (the platoon's
warm-up), so that the followers settle before the perturbation; speeds never go below zero.
"""

from __future__ import annotations

import math

import torch

from ..data.dataset import DT


def _times(steps: int, dt: float, dtype) -> torch.Tensor:
    return torch.arange(steps, dtype=dtype) * dt


def _speeds(v, dtype) -> torch.Tensor:
    return torch.as_tensor(v, dtype=dtype).reshape(-1, 1)


def constant(v, steps: int, dtype=torch.float64) -> torch.Tensor:
    """``v`` (scalar or ``(B,)``) held for ``steps`` samples."""
    return _speeds(v, dtype).expand(-1, steps).clone()


def braking_pulse(v, steps: int, start: float = 60.0, decel: float = 1.0, duration: float = 3.0,
                  dt: float = DT, dtype=torch.float64) -> torch.Tensor:
    """Brake at ``decel`` m/s^2 for ``duration`` s from ``start``, then accelerate back to ``v`` at
    the same rate (a speed dip of ``decel * duration`` m/s, clipped at 0, lasting ``2 duration`` s)."""
    t = _times(steps, dt, dtype) - start
    dip = decel * torch.clamp(torch.minimum(t, 2 * duration - t), min=0.0, max=duration)
    return torch.clamp(_speeds(v, dtype) - dip, min=0.0)


def sinusoid(v, steps: int, amplitude: float = 1.0, period: float = 20.0, start: float = 60.0,
             dt: float = DT, dtype=torch.float64) -> torch.Tensor:
    """``v - amplitude * sin(2 pi (t - start) / period)`` after ``start`` (a slowdown first), clipped at 0."""
    t = _times(steps, dt, dtype) - start
    wave = amplitude * torch.sin(2 * math.pi * t / period) * (t > 0)
    return torch.clamp(_speeds(v, dtype) - wave, min=0.0)
