"""Figure 6's error panel stays readable when an early episode drove into its leader."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest

from carfollow.report.figures import fig6_training


def _payload(errors):
    history = [{"episode": i, "reward_mean": 2.0, "calibration": {"spacing_rmspe": e},
                "validation": {"spacing_rmspe": 1.1 * e}} for i, e in enumerate(errors, 1)]
    return {"history": history, "selection": {"episode": 3, "rule": "honest"}}


@pytest.mark.parametrize("errors, scale", [
    ([8.0, 63.0, 148.0, 0.5, 0.4, 0.45, 0.38], "log"),  # one spike: linear would show every other point at 0
    ([0.9, 0.6, 0.5, 0.45, 0.4], "linear"),
])
def test_the_error_panel_turns_logarithmic_only_for_a_spike(tmp_path, monkeypatch, errors, scale):
    figures, close = [], plt.close
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure open to read its axes
    assert fig6_training(_payload(errors), "pooled", "ddpg_vrt", tmp_path / "f6.png").exists()
    (fig,) = figures
    assert fig.axes[1].get_yscale() == scale
    assert ("log scale" in fig.axes[1].get_ylabel()) == (scale == "log")
    close(fig)
