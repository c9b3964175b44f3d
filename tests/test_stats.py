"""tests for torchrl_hcg.utils.stats: IQM, stratified bootstrap intervals, P(X > Y), by hand"""
import numpy as np
import pytest

from torchrl_hcg.utils.stats import (
    interval_table,
    iqm,
    probability_of_improvement,
    probability_of_improvement_ci,
    stratified_bootstrap_ci,
)


def test_iqm_is_the_mean_of_the_middle_half():
    # 8 values, sorted -100, 1, 2, 3, 4, 5, 6, 100: drop the 2 lowest and the 2 highest,
    # mean of 2, 3, 4, 5 = 3.5 (the outliers do not move it)
    assert iqm(np.array([100.0, 1, 2, 3, 4, 5, 6, -100])) == pytest.approx(3.5)
    # over runs x tasks the runs of all tasks are pooled
    assert iqm(np.array([[0.0, 10.0], [1.0, 11.0], [2.0, 12.0], [3.0, 13.0]])) == pytest.approx(6.5)


def test_bootstrap_interval_brackets_the_point_and_shrinks_with_more_runs():
    rng = np.random.default_rng(0)
    few = rng.uniform(0, 1, 5)
    many = rng.uniform(0, 1, 500)
    p1, lo1, hi1 = stratified_bootstrap_ci(few, np.mean, reps=500)
    p2, lo2, hi2 = stratified_bootstrap_ci(many, np.mean, reps=500)
    assert lo1 <= p1 <= hi1 and lo2 <= p2 <= hi2
    assert hi2 - lo2 < (hi1 - lo1) / 3


def test_bootstrap_is_stratified_by_task():
    # task 0 always scores 0, task 1 always 1: a resample keeps one column each, so the mean
    # over runs and tasks is exactly 0.5 in every resample (a pooled bootstrap would vary)
    scores = np.array([[0.0, 1.0]] * 4)
    assert stratified_bootstrap_ci(scores, np.mean, reps=200) == (0.5, 0.5, 0.5)


def test_constant_scores_have_a_zero_width_interval():
    assert stratified_bootstrap_ci(np.full(3, 0.9), reps=100) == pytest.approx((0.9, 0.9, 0.9))


def test_probability_of_improvement_by_hand():
    # pairs (x, y): (0.9,0.1) 1, (0.9,0.85) 1, (0.8,0.1) 1, (0.8,0.85) 0 -> 3/4
    assert probability_of_improvement(np.array([0.9, 0.8]), np.array([0.1, 0.85])) == 0.75
    assert probability_of_improvement(np.array([0.5, 0.5]), np.array([0.5, 0.5])) == 0.5  # ties count half
    assert probability_of_improvement(np.array([1.0]), np.array([0.0])) == 1.0
    p, lo, hi = probability_of_improvement_ci(np.array([0.9, 0.8, 0.7]), np.array([0.1, 0.2, 0.3]), reps=200)
    assert (p, lo, hi) == (1.0, 1.0, 1.0)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="runs"):
        stratified_bootstrap_ci(np.zeros((0,)))
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(np.zeros((2, 2)), np.zeros((2, 3)))


def test_interval_table_rows():
    rows = interval_table({"a": np.array([1.0, 1.0, 1.0]), "b": np.array([0.0, 0.0])}, reps=50)
    assert [(r["method"], r["runs"], r["point"], r["low"], r["high"]) for r in rows] == [
        ("a", 3, 1.0, 1.0, 1.0), ("b", 2, 0.0, 0.0, 0.0)]
