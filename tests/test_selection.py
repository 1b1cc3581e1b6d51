"""Tests of mhdp.selection: greedy, lazy greedy, cost-aware and brute-force selection."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mhdp.errors import InputError
from mhdp.objectives import Objective, SetFunctionObjective
from mhdp.selection import (
    OPTIMIZERS,
    BruteForceResult,
    SelectionResult,
    all_orders,
    brute_force,
    greedy,
    lazy,
    mean_over_orders,
    random_selection,
    StopRule,
    select,
)

try:  # written by another helper; the test using it is skipped until it exists
    from mhdp.infogain import exact_information_gain
except Exception:  # pragma: no cover - depends on the state of the package
    exact_information_gain = None

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def modular(weights: dict) -> SetFunctionObjective:
    return SetFunctionObjective(list(weights), lambda s: sum(weights[a] for a in s))


def coverage_fn(sets: dict, weights):
    """Weighted coverage: total weight of the elements covered by the set (integer-exact)."""

    def fn(subset):
        covered = set()
        for a in subset:
            covered |= sets[a]
        return sum(weights[e] for e in covered)

    return fn


def coverage(sets: dict, weights) -> SetFunctionObjective:
    return SetFunctionObjective(list(sets), coverage_fn(sets, weights))


@st.composite
def coverage_instances(draw, max_actions=7, max_elements=8):
    n_actions = draw(st.integers(1, max_actions))
    n_elements = draw(st.integers(1, max_elements))
    weights = draw(st.lists(st.integers(0, 10), min_size=n_elements, max_size=n_elements))
    sets = {}
    for i in range(n_actions):
        members = draw(st.lists(st.booleans(), min_size=n_elements, max_size=n_elements))
        sets[f"a{i}"] = {e for e, m in enumerate(members) if m}
    return sets, weights


class ModularAdaptive:
    """Adaptive objective with fixed gains, logging commits."""

    adaptive = True

    def __init__(self, weights: dict):
        self.actions = tuple(weights)
        self.weights = dict(weights)
        self.log = []

    def gain(self, action):
        return self.weights[action]

    def commit(self, action):
        self.log.append(action)


class AdaptiveCoverage:
    """Expected coverage; committing an action reveals what it really covers.

    The gain of an action is the expected weight of the elements it would newly
    cover; it can only shrink as the covered set grows (adaptive submodular).
    """

    adaptive = True

    def __init__(self, weights, prob, realized):
        self.actions = tuple(prob)
        self.weights, self.prob, self.realized = weights, prob, realized
        self.covered = set()
        self.log = []
        self.n_gain_calls = 0

    def gain(self, action):
        self.n_gain_calls += 1
        return sum(self.weights[e] * p for e, p in self.prob[action].items() if e not in self.covered)

    def commit(self, action):
        assert action not in self.log
        self.log.append(action)
        self.covered |= self.realized[action]


def adaptive_toy(a_covers_y: bool) -> AdaptiveCoverage:
    weights = {"x": 4.0, "y": 3.0, "z": 2.0}
    prob = {"a": {"x": 1.0, "y": 0.5}, "b": {"y": 1.0}, "c": {"z": 1.0}}
    realized = {"a": {"x", "y"} if a_covers_y else {"x"}, "b": {"y"}, "c": {"z"}}
    return AdaptiveCoverage(weights, prob, realized)


# ---------------------------------------------------------------------------
# Objectives
# ---------------------------------------------------------------------------


def test_set_function_objective_gains_cache_and_protocol():
    calls = []

    def fn(s):
        calls.append(s)
        return float(len(s)) ** 0.5

    obj = SetFunctionObjective(["a", "b", "c"], fn)
    assert isinstance(obj, Objective)
    assert obj.adaptive is False
    assert obj.gain("a") == pytest.approx(1.0)
    assert obj.gain("b") == pytest.approx(1.0)
    assert obj.n_calls == 3  # {}, {a}, {b}
    obj.commit("a")
    assert obj.committed == ("a",)
    assert obj.gain("b") == pytest.approx(2**0.5 - 1)
    assert obj.n_calls == 4  # {a, b} is new; {a} is cached
    twin = obj.copy()
    twin.commit("b")
    assert obj.committed == ("a",) and twin.committed == ("a", "b")
    assert obj.value() == pytest.approx(1.0) and twin.value() == pytest.approx(2**0.5)


def test_set_function_objective_rejects_bad_actions():
    obj = modular({"a": 1, "b": 2})
    with pytest.raises(InputError):
        obj.gain("zzz")
    with pytest.raises(InputError):
        obj.commit("zzz")
    obj.commit("a")
    with pytest.raises(InputError):
        obj.commit("a")
    with pytest.raises(InputError):
        obj.gain("a")
    with pytest.raises(InputError):
        SetFunctionObjective(["a", "a"], len)
    with pytest.raises(InputError):
        SetFunctionObjective("ab", len)
    with pytest.raises(InputError):
        SetFunctionObjective(["a", 3], len)


# ---------------------------------------------------------------------------
# Greedy and lazy on hand-made functions
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["greedy", "lazy"])
def test_modular_sequence_and_ties(method):
    res = select(modular({"a": 1, "b": 5, "c": 3, "d": 5}), method, evaluate_last=True)
    assert isinstance(res, SelectionResult)
    assert res.sequence == ["b", "d", "c", "a"]  # b and d tie: b comes first
    assert res.chosen_gains == [5, 5, 3, 1]
    assert res.stopped_by is None
    assert res.cost_spent == 4
    assert res.method == method


@pytest.mark.parametrize("method", ["greedy", "lazy"])
def test_weighted_coverage_sequence(method):
    sets = {"x": {0, 1}, "y": {1, 2}, "z": {2, 3, 4}, "w": {0}}
    weights = [3, 2, 2, 1, 1]
    res = select(coverage(sets, weights), method, evaluate_last=True)
    # x (5), then z covers {2,3,4} (4), then y and w both gain 0: y first.
    assert res.sequence == ["x", "z", "y", "w"]
    assert res.chosen_gains == [5, 4, 0, 0]
    res2 = select(coverage(sets, weights), method, StopRule(budget=2))
    assert res2.sequence == ["x", "z"] and res2.stopped_by == "budget"


def test_greedy_counts_190_evaluations_like_the_paper():
    weights = {f"m{i}": float(20 - i) for i in range(19)}  # 20 modalities, 1 observed
    res = greedy(modular(weights))
    assert res.n_evaluations == 190
    assert res.evaluations_per_step == list(range(19, 0, -1))
    assert res.sequence == list(weights)
    assert [len(g) for g in res.gains] == list(range(19, 0, -1))
    # L = 1..19 greedy steps: the first L steps cost 19 + ... + (19 - L + 1).
    for L in range(1, 20):
        assert greedy(modular(weights), StopRule(budget=L)).n_evaluations == sum(range(19, 19 - L, -1))


def test_lazy_on_modular_needs_one_evaluation_per_step():
    weights = {f"m{i}": float(20 - i) for i in range(19)}
    res = lazy(modular(weights))
    assert res.sequence == list(weights)
    assert res.evaluations_per_step == [19] + [1] * 17 + [0]
    assert res.n_evaluations == 36
    assert math.isnan(res.chosen_gains[-1])  # taken without evaluation
    assert res.gains[-1] == {"m18": 2.0}  # its stale bound
    res_last = lazy(modular(weights), evaluate_last=True)
    assert res_last.n_evaluations == 37 and res_last.chosen_gains[-1] == 2.0


def test_lazy_strictly_fewer_evaluations_on_coverage():
    rng = np.random.default_rng(0)
    weights = [int(w) for w in rng.integers(1, 10, size=40)]
    sets = {f"m{i}": {int(e) for e in rng.choice(40, size=6, replace=False)} for i in range(19)}
    g = greedy(coverage(sets, weights))
    lz = lazy(coverage(sets, weights), evaluate_last=True)
    assert lz.sequence == g.sequence
    assert g.n_evaluations == 190
    assert lz.n_evaluations < g.n_evaluations
    # Stale values are upper bounds of the fresh ones.
    for step_l, step_g in zip(lz.gains, g.gains):
        assert step_l.keys() == step_g.keys()
        assert all(step_l[a] >= step_g[a] for a in step_g)


def test_lazy_never_reevaluates_within_a_step():
    rng = np.random.default_rng(1)
    weights = [int(w) for w in rng.integers(1, 10, size=30)]
    sets = {f"m{i}": {int(e) for e in rng.choice(30, size=8, replace=False)} for i in range(12)}
    res = lazy(coverage(sets, weights))
    for step in res.evaluated:
        assert len(step) == len(set(step))
    assert sum(res.evaluations_per_step) == res.n_evaluations


# ---------------------------------------------------------------------------
# Property tests on random weighted-coverage functions
# ---------------------------------------------------------------------------


@FAST
@given(coverage_instances(), st.data())
def test_lazy_equals_greedy(instance, data):
    sets, weights = instance
    budget = data.draw(st.one_of(st.none(), st.integers(0, len(sets) + 1)))
    g = greedy(coverage(sets, weights), StopRule(budget=budget))
    for evaluate_last in (False, True):
        lz = lazy(coverage(sets, weights), StopRule(budget=budget), evaluate_last=evaluate_last)
        assert lz.sequence == g.sequence
        assert lz.n_evaluations <= g.n_evaluations
        assert lz.stopped_by == g.stopped_by
        assert sum(lz.evaluations_per_step) == lz.n_evaluations
        fresh = [c for c in lz.chosen_gains if not math.isnan(c)]
        assert fresh == g.chosen_gains[: len(fresh)]
    expected = min(len(sets), budget) if budget is not None else len(sets)
    assert len(g.sequence) == expected
    assert len(set(g.sequence)) == len(g.sequence)


@FAST
@given(coverage_instances(max_actions=6), st.data())
def test_cost_aware_respects_time_budget(instance, data):
    sets, weights = instance
    costs = {a: data.draw(st.floats(0.1, 5.0)) for a in sets}
    time_budget = data.draw(st.floats(0.0, 12.0))
    fn = coverage_fn(sets, weights)
    results = {}
    for method in ("greedy", "lazy", "random"):
        obj = SetFunctionObjective(list(sets), fn)
        res = select(obj, method, StopRule(time_budget=time_budget), costs=costs, random_state=0)
        assert sum(costs[a] for a in res.sequence) <= time_budget
        assert res.cost_spent <= time_budget
        assert obj.committed == tuple(res.sequence)
        results[method] = res
    assert results["lazy"].sequence == results["greedy"].sequence
    assert results["lazy"].n_evaluations <= results["greedy"].n_evaluations
    # The result is at least as good as the best single affordable action, and
    # within (1 - 1/e)/2 of the best affordable set.
    value = fn(frozenset(results["greedy"].sequence))
    affordable = [
        frozenset(c)
        for r in range(len(sets) + 1)
        for c in itertools.combinations(sets, r)
        if sum(costs[a] for a in c) <= time_budget
    ]
    singles = [fn(s) for s in affordable if len(s) == 1]
    assert value >= max(singles, default=0)
    assert value >= (1 - 1 / math.e) / 2 * max(fn(s) for s in affordable) - 1e-9


@FAST
@given(coverage_instances(), st.data())
def test_unit_costs_reduce_to_greedy(instance, data):
    sets, weights = instance
    L = data.draw(st.integers(0, len(sets)))
    plain = greedy(coverage(sets, weights), StopRule(budget=L))
    ones = {a: 1.0 for a in sets}
    for method in ("greedy", "lazy"):
        with_costs = select(coverage(sets, weights), method, StopRule(time_budget=L), costs=ones)
        assert with_costs.sequence == plain.sequence
        assert with_costs.cost_spent == L
        only_time = select(coverage(sets, weights), method, StopRule(time_budget=float(L)))
        assert only_time.sequence == plain.sequence


@FAST
@given(coverage_instances(max_actions=6))
def test_brute_force_against_greedy(instance):
    sets, weights = instance
    fn = coverage_fn(sets, weights)
    actions = list(sets)
    res = brute_force(lambda s: -fn(s), actions)  # lower is better
    assert isinstance(res, BruteForceResult)
    g = greedy(coverage(sets, weights))
    for L in range(len(actions) + 1):
        greedy_value = fn(frozenset(g.sequence[:L]))
        assert res.best[L] <= -greedy_value
        assert res.best[L] <= res.average[L] + 1e-9
        assert res.average[L] <= res.worst[L] + 1e-9
        assert -res.best[L] == fn(res.best_sets[L]) and len(res.best_sets[L]) == L
        assert -res.worst[L] == fn(res.worst_sets[L])
        # Nemhauser et al.: greedy is within 1 - 1/e of the optimum.
        assert greedy_value >= (1 - 1 / math.e) * -res.best[L] - 1e-9
    up = brute_force(fn, actions, lower_is_better=False)
    assert up.best == [-b for b in res.best] and up.worst == [-w for w in res.worst]


@FAST
@given(coverage_instances(max_actions=5))
def test_mean_over_orders_equals_mean_over_subsets(instance):
    sets, weights = instance
    fn = coverage_fn(sets, weights)
    by_subsets = brute_force(fn, list(sets)).average
    by_orders = mean_over_orders(fn, list(sets))
    assert by_orders == pytest.approx(by_subsets)


def test_brute_force_sizes_and_orders():
    fn = coverage_fn({"a": {0}, "b": {0, 1}, "c": {2}}, [1, 2, 4])
    res = brute_force(fn, ["a", "b", "c"], max_size=2, lower_is_better=False)
    assert res.best == [0, 4, 7] and res.best_sets[2] == frozenset({"b", "c"})
    assert res.worst == [0, 1, 3]
    assert res.average == pytest.approx([0, (1 + 3 + 4) / 3, (3 + 5 + 7) / 3])
    assert len(list(all_orders(["a", "b", "c"]))) == 6
    assert mean_over_orders(fn, ["a", "b", "c"], max_size=2) == pytest.approx(res.average)
    with pytest.raises(InputError):
        brute_force(fn, ["a"], max_size=-1)


# ---------------------------------------------------------------------------
# Adaptive objectives
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["greedy", "lazy"])
@pytest.mark.parametrize("a_covers_y, expected", [(True, ["a", "c", "b"]), (False, ["a", "b", "c"])])
def test_adaptive_gains_after_commit_are_used(method, a_covers_y, expected):
    obj = adaptive_toy(a_covers_y)
    res = select(obj, method, evaluate_last=True)
    assert res.sequence == expected
    assert obj.log == expected  # committed in order, once each
    assert res.chosen_gains[0] == 5.5
    assert res.gains[1]["b"] == (0.0 if a_covers_y else 3.0)  # revealed observation used
    assert res.n_evaluations == obj.n_gain_calls


def test_gain_with_error_is_used_and_recorded():
    class Noisy(SetFunctionObjective):
        def gain(self, action):
            raise AssertionError("gain_with_error should be preferred")

        def gain_with_error(self, action):
            return SetFunctionObjective.gain(self, action), 0.25

    obj = Noisy(["a", "b", "c"], lambda s: sum({"a": 1, "b": 3, "c": 2}[x] for x in s))
    res = lazy(obj)
    assert res.sequence == ["b", "c", "a"]
    assert res.gain_errors[0] == {"a": 0.25, "b": 0.25, "c": 0.25}
    assert sum(len(e) for e in res.gain_errors) == res.n_evaluations


# ---------------------------------------------------------------------------
# Cost-aware: the best single action against the cost-benefit plan
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["greedy", "lazy"])
@pytest.mark.parametrize("adaptive", [False, True])
def test_best_single_action_beats_cost_benefit_plan(method, adaptive):
    costs = {"a": 10.0, "b": 1.0, "c": 1.0}
    weights = {"a": 10.0, "b": 2.0, "c": 2.0}
    obj = ModularAdaptive(weights) if adaptive else modular(weights)
    res = select(obj, method, StopRule(time_budget=10.0), costs=costs)
    # Cost-benefit takes b and c (ratio 2), after which a no longer fits: 4 < 10.
    assert res.sequence == ["a"]
    assert res.chosen_gains == [10.0]
    assert res.stopped_by == "time"
    assert res.cost_spent == 10.0
    assert res.alternatives == {"cost_benefit": 4.0, "best_single": 10.0}
    committed = obj.log if adaptive else list(obj.committed)
    assert committed == ["a"]


@pytest.mark.parametrize("method", ["greedy", "lazy"])
@pytest.mark.parametrize("adaptive", [False, True])
def test_cost_benefit_plan_beats_single_action(method, adaptive):
    costs = {"a": 10.0, "b": 1.0, "c": 1.0}
    weights = {"a": 3.0, "b": 2.0, "c": 2.0}
    obj = ModularAdaptive(weights) if adaptive else modular(weights)
    res = select(obj, method, StopRule(time_budget=10.0), costs=costs)
    assert res.sequence == ["b", "c"]
    assert res.stopped_by == "time"
    assert res.cost_spent == 2.0
    committed = obj.log if adaptive else list(obj.committed)
    assert committed == ["b", "c"]


def test_cost_aware_without_time_budget_ranks_by_gain_per_cost():
    res = greedy(modular({"a": 4.0, "b": 3.0}), costs={"a": 4.0, "b": 1.0})
    assert res.sequence == ["b", "a"] and res.cost_spent == 5.0 and res.stopped_by is None


# ---------------------------------------------------------------------------
# Stopping rules, random, errors
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["greedy", "lazy"])
def test_stop_gain(method):
    res = select(modular({"a": 5.0, "b": 3.0, "c": 1.0, "d": 0.5}), method, StopRule(gain=1.0))
    assert res.sequence == ["a", "b", "c"]
    assert res.stopped_by == "gain"
    assert len(res.gains) == 4 and res.gains[-1] == {"d": 0.5}  # the evaluated, untaken step
    assert sum(res.evaluations_per_step) == res.n_evaluations


@pytest.mark.parametrize("method", ["greedy", "lazy", "random"])
def test_stop_confidence(method):
    class Confident(SetFunctionObjective):
        def confidence(self):
            return len(self.committed) / len(self.actions)

    obj = Confident(["a", "b", "c", "d"], len)
    res = select(obj, method, StopRule(confidence=0.5), random_state=3)
    assert len(res.sequence) == 3  # 0.5 is not above 0.5; 0.75 is
    assert res.stopped_by == "confidence"
    with pytest.raises(InputError):
        select(modular({"a": 1}), method, StopRule(confidence=0.5))


def test_stopped_by_budget_and_exhausted():
    assert greedy(modular({"a": 1, "b": 2}), StopRule(budget=2)).stopped_by == "budget"
    assert greedy(modular({"a": 1, "b": 2}), StopRule(budget=5)).stopped_by == "exhausted"
    assert greedy(modular({"a": 1, "b": 2})).stopped_by is None
    assert greedy(modular({"a": 1, "b": 2}), StopRule(budget=0)).sequence == []
    assert greedy(modular({"a": 1, "b": 2}), StopRule(time_budget=0.5)).stopped_by == "time"


def test_random_is_reproducible_and_evaluation_free():
    weights = {f"m{i}": i for i in range(10)}
    r1 = select(modular(weights), "random", random_state=42)
    r2 = random_selection(modular(weights), random_state=42)
    assert r1.sequence == r2.sequence
    assert sorted(r1.sequence) == sorted(weights)
    assert r1.n_evaluations == 0 and all(math.isnan(g) for g in r1.chosen_gains)
    orders = {tuple(select(modular(weights), "random", random_state=s).sequence) for s in range(5)}
    assert len(orders) > 1
    short = select(modular(weights), "random", StopRule(budget=3), random_state=np.random.default_rng(0))
    assert len(short.sequence) == 3 and short.stopped_by == "budget"
    costs = {a: 1.0 + i % 3 for i, a in enumerate(weights)}
    timed = select(modular(weights), "random", StopRule(time_budget=4.0), costs=costs, random_state=1)
    assert sum(costs[a] for a in timed.sequence) <= 4.0 and timed.stopped_by == "time"


def test_invalid_arguments():
    obj = modular({"a": 1, "b": 2})
    assert set(OPTIMIZERS) == {"greedy", "lazy", "random"}
    with pytest.raises(InputError, match="unknown selection method"):
        select(obj, "nope")
    with pytest.raises(InputError):
        select(obj, "greedy", StopRule(time_budget=3), costs={"a": -1.0, "b": 1.0})
    with pytest.raises(InputError):
        select(obj, "greedy", StopRule(time_budget=3), costs={"a": 0.0, "b": 1.0})
    with pytest.raises(InputError):
        select(obj, "lazy", StopRule(time_budget=3), costs={"a": 1.0, "b": 1.0, "zzz": 1.0})
    with pytest.raises(InputError):
        select(obj, "lazy", StopRule(time_budget=3), costs={"a": 1.0})
    with pytest.raises(InputError):
        select(obj, "greedy", StopRule(budget=-1))
    with pytest.raises(InputError):
        select(obj, "greedy", StopRule(time_budget=-1.0))
    with pytest.raises(InputError):
        select(object(), "greedy")
    assert obj.committed == ()


# ---------------------------------------------------------------------------
# Exact information gain (mhdp.infogain), when available
# ---------------------------------------------------------------------------


def _first_divergence_is_a_near_tie(obj_factory, seq_lazy, seq_greedy, tol=1e-9):
    """True if the sequences agree, or first differ where greedy's gains nearly tie."""
    obj = obj_factory()
    for a_l, a_g in zip(seq_lazy, seq_greedy):
        if a_l != a_g:
            return abs(obj.gain(a_l) - obj.gain(a_g)) <= tol
        obj.commit(a_g)
    return len(seq_lazy) == len(seq_greedy)


@pytest.mark.skipif(exact_information_gain is None, reason="mhdp.infogain.exact_information_gain is not importable")
@settings(max_examples=25, deadline=None)
@given(
    n_categories=st.integers(2, 3),
    n_samples=st.integers(1, 3),
    dims=st.lists(st.integers(2, 3), min_size=4, max_size=4),
    counts=st.lists(st.integers(1, 2), min_size=4, max_size=4),
    seed=st.integers(0, 2**32 - 1),
)
def test_lazy_equals_greedy_on_exact_information_gain(n_categories, n_samples, dims, counts, seed):
    rng = np.random.default_rng(seed)
    pi = rng.dirichlet(np.ones(n_categories), size=n_samples)
    emissions = [rng.dirichlet(np.ones(d), size=n_categories) for d in dims]
    actions = [f"m{i}" for i in range(4)]

    def ig(subset):
        idx = [i for i, a in enumerate(actions) if a in subset]
        if not idx:
            return 0.0
        return float(exact_information_gain(pi, [emissions[i] for i in idx], [counts[i] for i in idx]))

    def factory():
        return SetFunctionObjective(actions, ig)

    g = greedy(factory())
    lz = lazy(factory(), evaluate_last=True)
    assert lz.n_evaluations <= g.n_evaluations
    assert _first_divergence_is_a_near_tie(factory, lz.sequence, g.sequence)


# ---------------------------------------------------------------------------
# The step-by-step engine (ask / tell)
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["greedy", "lazy", "random"])
@given(instance=coverage_instances(), data=st.data())
@FAST
def test_engine_taking_every_decision_is_select(method, instance, data):
    from mhdp.selection import Engine, StopRule

    sets, weights = instance
    budget = data.draw(st.one_of(st.none(), st.integers(0, len(sets))))
    a = select(coverage(sets, weights), method, StopRule(budget=budget), random_state=3)
    eng = Engine(coverage(sets, weights), method, StopRule(budget=budget), random_state=3)
    while (d := eng.next_decision()) is not None:
        assert eng.next_decision() is d  # computed once
        eng.take(d.action)
    b = eng.result()
    assert (a.sequence, a.gains, a.n_evaluations, a.stopped_by) == (b.sequence, b.gains, b.n_evaluations, b.stopped_by)


@pytest.mark.parametrize("method", ["greedy", "lazy"])
@given(instance=coverage_instances(), data=st.data())
@FAST
def test_engine_goes_on_from_what_was_really_done(method, instance, data):
    """Whatever the caller takes instead of a decision, each later decision is greedy's choice given what was taken."""
    from mhdp.selection import Engine

    sets, weights = instance
    fn = coverage_fn(sets, weights)
    eng = Engine(coverage(sets, weights), method)
    taken = []
    while (d := eng.next_decision()) is not None:
        left = [a for a in sets if a not in taken]
        best = max(fn(frozenset(taken) | {a}) - fn(frozenset(taken)) for a in left)
        assert fn(frozenset(taken) | {d.action}) - fn(frozenset(taken)) == best
        pick = data.draw(st.sampled_from(left))
        eng.take(pick)
        taken.append(pick)
    assert sorted(taken) == sorted(sets) and eng.result().sequence == taken


def test_engine_refuses_impossible_actions():
    from mhdp.selection import Engine

    eng = Engine(modular({"a": 1.0, "b": 2.0}), "lazy")
    eng.take("a")  # before any decision
    assert eng.next_decision().action == "b"
    with pytest.raises(InputError, match="cannot be taken"):
        eng.take("a")
    eng.take("b")
    assert eng.next_decision() is None and eng.done
    with pytest.raises(InputError, match="has ended"):
        eng.take("b")


@pytest.mark.parametrize("bad, match", [
    (dict(confidence=7.0), "probability"), (dict(confidence=-0.1), "probability"), (dict(confidence="x"), "number"),
    (dict(gain=float("nan")), "number"), (dict(budget=-1), "budget"), (dict(budget=1.5), "budget"),
    (dict(time_budget=-2.0), "time_budget"), (dict(time_budget=float("nan")), "time_budget")])
def test_stop_rule_refuses_bad_values(bad, match):
    with pytest.raises(InputError, match=match):
        StopRule(**bad)
