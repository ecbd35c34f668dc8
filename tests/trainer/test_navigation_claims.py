"""The navigation page's claims read the results the way the page says: IRvS >= RvS with one standard error of
slack, and the tilt judged only on datasets whose goals the state tells apart."""

from trainer.experiments.navigation.report import TILT_MIN_DELTA, claims


def _row(value: float, irvs: float, rvs: float, scores: dict[str, float]) -> dict:
    return {
        "value": value,
        "algos": {"irvs": {"mean": irvs, "no_goal_mean": 0.1}, "rvs": {"mean": rvs, "no_goal_mean": 0.5}},
        "irvs_selection": {"eta_inv": 1.0, "scores": scores},
    }


def _results(rows: list[dict]) -> dict:
    config = {"algos": ["irvs", "rvs"], "test_episodes": 1000, "seeds": [0, 1, 2], "selection_episodes": 300}
    return {"delta": {"config": config, "rows": rows}}


def test_a_flat_selection_below_the_tilt_threshold_is_reported_not_failed() -> None:
    spread = {"0": 0.40, "1": 0.80}
    flat = {"0": 0.50, "1": 0.51}
    results = _results([_row(0.1, 0.8, 0.5, spread), _row(TILT_MIN_DELTA / 10, 0.5, 0.2, flat)])
    tilt = next(c for c in claims(results) if c[0].startswith("the selection scores"))
    assert tilt[1] is True
    assert "not expected to differ: delta=0.001" in tilt[2]


def test_a_flat_selection_where_the_goals_differ_fails() -> None:
    flat = {"0": 0.50, "1": 0.51}
    tilt = next(c for c in claims(_results([_row(0.1, 0.8, 0.5, flat)])) if c[0].startswith("the selection"))
    assert tilt[1] is False and "flat: delta=0.1" in tilt[2]


def test_irvs_below_rvs_by_more_than_one_standard_error_fails() -> None:
    scores = {"0": 0.4, "1": 0.8}
    held = claims(_results([_row(0.1, 0.80, 0.81, scores)]))[0]
    missed = claims(_results([_row(0.1, 0.75, 0.81, scores)]))[0]
    assert held[1] is True and missed[1] is False and "0.750 < 0.810" in missed[2]
