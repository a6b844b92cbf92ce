"""gapl.experiments.tables on a tiny fake result set with known means, stds and p-values."""

import math

import pytest
from scipy import stats

from gapl.experiments.tables import (
    PAPER,
    aggregate,
    best_baseline,
    confidence_interval,
    fmt_mean_std,
    fmt_p,
    markdown_table,
    welch,
)


def welch_by_hand(a, b):
    """Welch's t and two-sided p straight from the formula (t distribution survival function)."""
    na, nb = len(a), len(b)
    ma, mb = sum(a) / na, sum(b) / nb
    va = sum((x - ma) ** 2 for x in a) / (na - 1)
    vb = sum((x - mb) ** 2 for x in b) / (nb - 1)
    se2 = va / na + vb / nb
    t = (ma - mb) / math.sqrt(se2)
    df = se2**2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))
    return t, df, 2 * stats.t.sf(abs(t), df)


# per-seed collision rates / returns of three fake methods
FAKE = {
    "gapl": {"cr": [0.0, 0.125, 0.0, 0.125], "reward": [20.0, 18.0, 22.0, 21.0]},
    "world_model": {"cr": [0.25, 0.375, 0.25, 0.5, 0.375], "reward": [10.0, 12.0, 9.0, 11.0, 13.0]},
    "saycan": {"cr": [0.25, 0.375, 0.25, 0.5, 0.375], "reward": [15.0, 14.0, 16.0, 15.0, 15.0]},  # same CR, more return
    "random": {"cr": [0.9, 1.0], "reward": [1.0, 2.0]},
}


def test_aggregate_known_mean_and_sample_std():
    s = aggregate([1.0, 2.0, 3.0, 4.0])
    assert s["mean"] == 2.5 and s["n"] == 4
    assert s["std"] == pytest.approx(math.sqrt(5 / 3))  # ddof = 1: sum of squares 5 over n - 1 = 3
    one = aggregate([7.0, None, float("nan")])
    assert one == {"mean": 7.0, "std": None, "n": 1, "values": [7.0]}
    assert aggregate([])["mean"] is None


def test_welch_matches_the_formula_and_a_known_value():
    a, b = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0]
    t, df, p = welch_by_hand(a, b)
    res = welch(a, b)
    assert res["t"] == pytest.approx(t) and res["df"] == pytest.approx(df) and res["p"] == pytest.approx(p)
    # the same numbers worked out on paper: t = -3.5 / sqrt(29/12) = -2.2514, df = 5.52
    assert t == pytest.approx(-2.2514, abs=1e-4) and df == pytest.approx(5.5208, abs=1e-3)
    assert 0.06 < p < 0.075
    # the fake GAPL vs its best baseline
    res = welch(FAKE["gapl"]["cr"], FAKE["saycan"]["cr"])
    assert res["p"] == pytest.approx(welch_by_hand(FAKE["gapl"]["cr"], FAKE["saycan"]["cr"])[2])
    assert res["p"] < 0.01


def test_welch_is_na_for_one_seed_or_two_constant_samples():
    assert welch([0.1], [0.2, 0.3])["p"] is None
    assert "n < 2" in welch([0.1], [0.2, 0.3])["reason"]
    res = welch([0.0, 0.0, 0.0], [1.0, 1.0])
    assert res["p"] is None and "std 0" in res["reason"]
    # one side constant is fine: Welch's variance comes from the other side
    assert welch([0.0, 0.0, 0.0], [1.0, 2.0, 1.5])["p"] is not None


def test_best_baseline_lowest_collision_rate_ties_by_return():
    agg = {name: {k: aggregate(v) for k, v in d.items()} for name, d in FAKE.items()}
    assert best_baseline(agg, ["world_model", "saycan", "random"]) == "saycan"
    assert best_baseline(agg, ["world_model", "random"]) == "world_model"
    assert best_baseline(agg, ["random", "missing"]) == "random"
    assert best_baseline(agg, ["missing"]) is None


def test_confidence_interval():
    s = aggregate([1.0, 2.0, 3.0, 4.0])
    lo, hi = confidence_interval(s)
    half = stats.t.ppf(0.975, 3) * math.sqrt(5 / 3) / 2
    assert (lo, hi) == pytest.approx((2.5 - half, 2.5 + half))
    assert confidence_interval(aggregate([1.0])) is None


def test_formatting():
    assert fmt_mean_std(aggregate([0.0, 0.125, 0.0, 0.125]), scale=100) == "6.25 ± 7.22"
    assert fmt_mean_std(aggregate([3.0])) == "3.00 (n=1)"
    assert fmt_mean_std(None) == "n/a" and fmt_mean_std(aggregate([])) == "n/a"
    assert fmt_p(1.13e-3) == "1.13e-3" and fmt_p(0.0612) == "0.061" and fmt_p(None) == "n/a"
    assert fmt_p(float("nan")) == "n/a"
    table = markdown_table(["method", "CR"], [["gapl", "1 ± 0"], ["a|b", "2"]])
    assert table.splitlines() == ["| method | CR |", "|:---|---:|", "| gapl | 1 ± 0 |", "| a\\|b | 2 |"]
    with pytest.raises(ValueError, match="row 0 has 1 cells"):
        markdown_table(["a", "b"], [["x"]])


def test_paper_numbers_quoted():
    assert [PAPER["table1"][s]["gapl"]["cr"][0] for s in ("highway", "merge", "roundabout", "intersection")] == [
        2.18, 2.72, 4.74, 5.18]
    assert PAPER["appf"]["blue"] == (0.3, 0.6, 0.1) and all(math.isclose(sum(w), 1.0) for w in PAPER["appf"].values())


def test_default_shaped_reward_weights_are_the_papers_best_appendix_f_entry():
    from gapl.decision.utility import SHAPED_REWARD_WEIGHTS
    from gapl.experiments.tables import PAPER

    assert PAPER["appf"][PAPER["appf_best"]] == SHAPED_REWARD_WEIGHTS
