"""The report reads every seed, not the first: the IDM-at-bound list, the selection table and
Figure 7 on pooled data, and the collisions table (each was seed 0's alone on the NGSIM I-80 run)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.container import BarContainer

from carfollow.analysis import seeds as S
from carfollow.report.figures import _seed_range, fig7_errors, floor_label
from carfollow.report.writer import bounds_md, collisions_md, selection_md


def _idm(name, v0, beta):
    """One IDM seed's entry in ``per_seed``, as validate_stage writes it."""
    hits = [{"param": "v0", "value": v0, "bound": "upper", "limit": 41.7}] if v0 > 41.2 else []
    hits += [{"param": "beta", "value": beta, "bound": "upper", "limit": 10.0}] if beta > 9.9 else []
    return {"checkpoints": {"pooled": f"{name}.pt"}, "diagnostics": {"pooled": {"at_bounds": hits}}}


def test_the_bounds_list_names_every_seed_that_hit_a_bound():
    per_seed = {str(k): _idm(f"s{k}", v0, beta)
                for k, (v0, beta) in enumerate([(41.67, 9.98), (41.69, 4.0), (30.0, 9.95)])}
    entry = {"diagnostics": per_seed["0"]["diagnostics"], "per_seed": per_seed,
             "checkpoints": per_seed["0"]["checkpoints"]}
    text = bounds_md({"models": {"idm": entry}})
    assert "- IDM, driver pooled: v0 at its upper bound 41.7 in 2 of 3 seeds (41.67, 41.69)" in text
    assert "- IDM, driver pooled: beta at its upper bound 10 in 2 of 3 seeds (9.98, 9.95)" in text
    # a seed that recorded no diagnostics is left out of the count, not replaced by seed 0's
    del per_seed["2"]["diagnostics"]
    text = bounds_md({"models": {"idm": entry}})
    assert "v0 at its upper bound 41.7 in 2 of 2 seeds" in text and "beta at its upper bound 10 in 1 of 2 seeds" in text
    # kinds that check no bounds record no diagnostics
    assert bounds_md({"models": {"ddpg_v": {"diagnostics": {}, "per_seed": {"0": {"checkpoints": {"x": "nowhere.pt"}}}}}}) == ""


def _selection(v, episode):
    return {"honest": {"spacing_rmspe": v, "speed_rmspe": v / 4, "episode": episode, "kept": True,
                       "drivers": {"pooled": {"episode": episode, "spacing_rmspe": v, "speed_rmspe": v / 4}}}}


def test_the_selection_table_of_a_pooled_driver_shows_the_seeds_spread_not_an_empty_interval():
    entry = {"per_seed": {str(k): {"selection": _selection(v, ep)} for k, (v, ep) in
                          enumerate([(0.47, 44), (0.40, 30), (0.45, 48)])}}
    table = selection_md({"models": {"ddpg_v": entry}, "selection_holdout": 0.15})
    row = next(line for line in table.splitlines() if line.startswith("| DDPGv | honest"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3] == f"{np.mean([0.47, 0.40, 0.45]):.3f} [0.400, 0.470]"
    assert cells[4] == f"{np.mean([0.47, 0.40, 0.45]) / 4:.3f} [0.100, 0.117]"
    assert (cells[5], cells[6]) == ("40.7", "3")
    assert "[–, –]" not in table and "lowest, highest seed" in table


def test_the_collisions_table_sums_every_seed_intra_and_inter():
    def seed(intra_coll, inter, ckpt):
        return {"intra": {"a": {"collisions": intra_coll, "periods": 5}, "b": {"collisions": 0, "periods": 5}},
                "inter": {"collisions": inter}, "checkpoints": {"a": ckpt + "a", "b": ckpt + "b"}}

    m1, m2 = [[9, 1], [2, 9]], [[9, 0], [3, 9]]  # the diagonal is intra-driver: not counted
    entry = {"collisions": {"validation": 1, "validation_periods": 10, "inter": 3, "inter_periods": 10},
             "per_seed": {"0": seed(1, m1, "x"), "1": seed(2, m2, "y")}}
    loess = {**entry, "per_seed": {"0": seed(1, m1, "z"), "1": seed(1, m1, "z")}}  # same fit under both seeds
    table = collisions_md({"models": {"idm": entry, "loess": loess, "nna": {"intra": {"a": {"collisions": 1, "periods": 5}}}}})
    assert "| IDM | 3/20 | 6/20 |" in table
    assert "| Loess | 1/10 | 3/10 |" in table
    assert "| NNa | 1/5 | – |" in table  # one seed without per_seed, no inter-driver validation
    assert S.inter_collisions({"collisions": {"validation": 0}}) is None


def test_figure_7_of_a_pooled_driver_draws_the_seeds_range(tmp_path, monkeypatch):
    def seed(v):
        return {"intra": {"pooled": {"spacing_rmspe": v, "speed_rmspe": v / 4}}, "checkpoints": {}}

    models = {"ddpg_s": {"per_seed": {"0": seed(4.441), "1": seed(0.400), "2": seed(0.439)}},
              "idm": {"per_seed": {"0": seed(0.361), "1": seed(0.362), "2": seed(0.360)}}}
    assert _seed_range(models["ddpg_s"], "spacing_rmspe") == (np.mean([4.441, 0.400, 0.439]), 0.400, 4.441)
    assert _seed_range(models["idm"], "speed_rmspe") == (np.mean([0.361, 0.362, 0.360]) / 4, 0.360 / 4, 0.362 / 4)
    results = {"models": models, "comparison": {"unit": "period", "seeds": ["0", "1", "2"], "ci": {"idm": {}}},
               "floors": {"zero_acceleration": {"label": "Zero acc.", **seed(2.122)},
                          "oracle": {"label": "Oracle", **seed(0.300)}}}
    figures, close = [], plt.close
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure open to read what it draws
    path = fig7_errors(results, tmp_path / "fig7.png")
    (fig,) = figures
    try:
        assert path.exists() and "mean over 3 seeds" in fig.get_suptitle()
        # per panel: spacing, then speed (= spacing / 4 here); zero acceleration (2.122) lies off the
        # capped spacing axis: named in the legend, not drawn
        panels = [(1.0, "Zero acc. 2.122 (off scale)", [0.3]), (0.25, "Zero acc. 0.530", [0.075, 2.122 / 4])]
        for ax, (scale, zero, drawn) in zip(fig.axes, panels, strict=True):
            (bars,) = [c for c in ax.containers if isinstance(c, BarContainer)]
            assert [t.get_text() for t in ax.get_xticklabels()] == ["DDPGs", "IDM"]
            heights = [r.get_height() for r in bars.patches]
            assert heights == pytest.approx([scale * np.mean([4.441, 0.400, 0.439]), scale * np.mean([0.361, 0.362, 0.360])])
            # whiskers from the lowest to the highest seed, one vertical segment per bar
            whiskers = bars.errorbar.lines[2][0].get_segments()
            assert [y for w in whiskers for y in (w[0][1], w[1][1])] == pytest.approx(
                [scale * 0.400, scale * 4.441, scale * 0.360, scale * 0.362])
            legend = [t.get_text() for t in ax.get_legend().get_texts()]
            assert "pooled driver" in legend and f"Oracle {scale * 0.3:.3f}" in legend and zero in legend
            lines = sorted(line.get_ydata()[0] for line in ax.lines  # the reference rows (caps are unlabelled)
                           if not line.get_label().startswith("_") and len(line.get_ydata()))
            assert lines == pytest.approx(drawn)
    finally:
        for f in figures:
            close(f)


def test_figure_7_names_a_reference_row_that_lies_off_its_axis():
    # the axis is capped at the models' range; zero acceleration (RMSPE 2.1 on TransFollower,
    # 13.7 on I-80) used to vanish from the spacing panel without a word
    assert floor_label("Zero acc.", 2.122, pooled=True) == "Zero acc. 2.122 (off scale)"
    assert floor_label("Zero acc.", 0.292, pooled=True) == "Zero acc. 0.292"
    assert floor_label("Oracle", 0.1, pooled=False) == "Oracle (intra) 0.100"


def test_validate_stage_keeps_each_seeds_diagnostics_for_the_bounds_list(tmp_path):
    # the contract the bounds list reads: every seed's calibration diagnostics in per_seed
    from carfollow.data.dataset import Dataset
    from carfollow.reproduce import validate_stage

    from .helpers import known_idm_periods

    ds = Dataset(known_idm_periods(n_periods=2, driver="pooled"))
    score = {"spacing_rmspe": 0.2, "speed_rmspe": 0.05, "collisions": 0, "periods": 1}

    def seed(k, v0):
        hits = [{"param": "v0", "value": v0, "bound": "upper", "limit": 41.7}] if v0 > 41.2 else []
        return {"drivers": {"pooled": {"validation": score, "calibration": score}},
                "checkpoints": {"pooled": f"s{k}.pt"}, "diagnostics": {"pooled": {"at_bounds": hits}}}

    fitted = {"idm": {"kind": "idm", "fit_seconds": 1.0,
                      "per_seed": {str(k): seed(k, v0) for k, v0 in enumerate([30.0, 41.69, 41.68])}}}
    models = validate_stage(ds, fitted, tmp_path, {"pooled": "conservative"})
    assert [models["idm"]["per_seed"][s]["diagnostics"] for s in "012"] == \
        [fitted["idm"]["per_seed"][s]["diagnostics"] for s in "012"]
    assert "v0 at its upper bound 41.7 in 2 of 3 seeds (41.69, 41.68)" in bounds_md({"models": models})
