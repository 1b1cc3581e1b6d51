"""Deterministic balancing of modalities and alpha0 from the data."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mhdp._balance import alpha0_ml, balance_targets, round_to_total


@given(st.lists(st.integers(0, 10**6), min_size=1, max_size=12), st.integers(1, 5000))
@settings(max_examples=200, deadline=None)
def test_round_to_total_is_the_nearest_histogram(row, n):
    row = np.array(row)
    out = round_to_total(row, n)
    if row.sum() == 0:
        assert out.sum() == 0
        return
    assert out.sum() == n and np.all(out >= 0)
    exact = row * n / row.sum()
    assert np.all(np.abs(out - exact) < 1.0)  # each bin within one of n * h / sum(h)
    assert np.array_equal(round_to_total(row, n), out)  # deterministic
    if row.sum() == n:
        assert np.array_equal(out, row)


def test_round_to_total_rows_and_down_only():
    h = np.array([[1, 1, 1], [0, 0, 0], [300, 100, 0], [1, 2, 0]])
    out = round_to_total(h, 10)
    assert out.sum(axis=1).tolist() == [10, 0, 10, 10]
    assert out[0].tolist() == [4, 3, 3]  # ties go to the lower bin
    assert out[2].tolist() == [8, 2, 0]  # an empty bin stays empty
    down = round_to_total(h, 10, up=False)
    assert down[0].tolist() == [1, 1, 1] and down[2].tolist() == [8, 2, 0]
    for r in range(4):  # rows independent of each other
        assert np.array_equal(round_to_total(h[r], 10), out[r])


def test_balance_targets_only_when_the_sizes_differ_wildly():
    same = {"a": np.full((3, 4), 5), "b": np.full((3, 2), 20)}
    assert balance_targets(same) == {}  # 20 vs 40 features: comparable
    wild = {"a": np.full((3, 4), 5), "b": np.full((3, 2), 500)}
    assert balance_targets(wild) == {"a": 100, "b": 100}
    assert balance_targets({"a": np.ones((2, 3))}) == {}


def test_alpha0_ml_recovers_the_concentration_of_planted_categories():
    rng = np.random.default_rng(0)
    counts = {}
    assign = np.repeat(np.arange(30), 4)
    for m, a in (("peaked", 0.05), ("flat", 5.0)):
        theta = rng.dirichlet(np.full(8, a), size=30)
        counts[m] = np.stack([rng.multinomial(200, theta[k]) for k in assign])
    got = alpha0_ml(counts, assign)
    assert got["peaked"] <= 0.1 and got["flat"] >= 2.0
