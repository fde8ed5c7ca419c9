"""The report says beside its row when a model has not learnt to follow at the run's size (more than
10 % of its validation periods collide, or its spacing RMSPE is above zero acceleration's)."""

from carfollow.report import writer as W


def _entry(rmspe: float, collisions: int, periods: int = 10) -> dict:
    intra = {d: {"spacing_rmspe": rmspe, "speed_rmspe": 0.1, "collisions": collisions, "periods": periods}
             for d in ("D01", "D02")}
    # intra_mean: what the validate stage writes beside the per-driver scores
    return {"intra": intra, "intra_mean": {"spacing_rmspe": {"mean": rmspe, "std": 0.0}}, "fit_seconds": 1.0,
            "checkpoints": {}}


def test_models_that_collide_or_lose_to_zero_acceleration_are_named_with_why():
    results = {"models": {"ddpg_s": _entry(26.3, 8), "ddpg_v": _entry(0.2, 1), "idm": _entry(0.25, 0),
                          "nna": _entry(2.5, 0)},
               "floors": {"zero_acceleration": {**_entry(2.1, 0), "label": "zero acceleration", "what": "a = 0"}}}
    bad = W.not_following(results)
    assert set(bad) == {"ddpg_s", "nna"}  # ddpg_v: 2/20 collide, at 10 % not above it
    assert bad["ddpg_s"].startswith("collides in 16/20 validation periods")
    assert "above zero acceleration's 2.100" in bad["ddpg_s"] and "collides" not in bad["nna"]
    table = W.headline_md(results)
    assert "| DDPGs (not following at this size) |" in table and "| DDPGv |" in table
    assert "**Not following at this size**: DDPGs (collides in 16/20" in table and "make reproduce" in table
    results["models"] = {"idm": _entry(0.25, 0)}
    assert W.not_following(results) == {} and "Not following" not in W.headline_md(results)
