"""Decisions that do not hang on the seed: more recognitions for near-ties, paired errors, the tie rule."""

import math
from collections import Counter

import numpy as np
import pytest

from mhdp.active import ActivePerception, RecognitionSettings, set_code
from mhdp.decision import DECISION_MC, AdaptiveMC
from mhdp.session import plan
from mhdp.errors import InputError
from mhdp.session import Session

K = 400
# objects of the small synthetic problem whose best first action (m3) leads the second by 2-4 standard
# deviations of the gap of one K-sample estimate (checked in test_large_gaps_are_unanimous itself)
CLEAR = [42, 57]


def _obs(data, j):
    return {"m1": data.observation(j)["m1"]}


def test_large_gaps_are_unanimous_and_settled_at_once(small_model, small_data):
    for j in CLEAR:
        # the reference: the gap of single-recognition estimates over independent seeds
        ref = [Session(small_model, _obs(small_data, j), settings=RecognitionSettings(n_samples=K), random_state=100 + s, mc=None).suggest().gains
               for s in range(6)]
        gap = np.array([g["m3"].value - max(e.value for a, e in g.items() if a != "m3") for g in ref])
        assert gap.mean() > 2 * gap.std(ddof=1)
        sugs = [Session(small_model, _obs(small_data, j), settings=RecognitionSettings(n_samples=K), random_state=s).suggest() for s in range(5)]
        assert [s.action for s in sugs] == ["m3"] * 5
        assert all(s.tied == () for s in sugs)


def test_the_default_is_more_stable_than_one_recognition(small_model, small_data):
    objects = [0, 9, 24, 36, 45, 60]  # near-ties at K = 400

    def agreement(mc):
        n = 0
        for j in objects:
            acts = [Session(small_model, _obs(small_data, j), settings=RecognitionSettings(n_samples=K), random_state=s, mc=mc).suggest().action
                    for s in range(5)]
            n += Counter(acts).most_common(1)[0][1]
        return n / (5 * len(objects))

    assert agreement(DECISION_MC) > agreement(None)


def test_tie_rule_fires_only_within_z_standard_errors(small_model, small_data):
    ap = ActivePerception(small_model, settings=RecognitionSettings(n_samples=K))
    mc = DECISION_MC
    fired = 0
    for j in [0, 3, 9, 42]:
        for seed in range(3):
            cache = ap.caches(seed)[0]
            cache.add(_obs(small_data, j))
            d = ap.decide(cache, ["m2", "m3", "m4", "m5"], mc)
            assert d.best == max(d.estimates, key=lambda a: d.estimates[a].value)
            if d.tied:
                fired += 1
                assert d.best in d.tied and d.action == d.tied[0]  # no costs: the first in action order
                assert d.draws[d.best] == mc.max_draws
                for a in d.tied:
                    if a != d.best:
                        gap, se = d.gaps[a]
                        assert gap <= mc.z * se
                for a in set(d.gaps) - set(d.tied):
                    gap, se = d.gaps[a]
                    assert gap > mc.z * se
            else:
                assert d.action == d.best
                z = mc.z if d.draws[d.best] == mc.max_draws else mc.z_stop
                for a, (gap, se) in d.gaps.items():
                    assert gap > z * se
    assert 0 < fired < 12  # both outcomes occur on these objects


def test_identical_actions_are_a_tie_broken_by_cost_then_order(small_model, small_data):
    actions = {"a": ["m2"], "b": ["m2"], "c": ["m5"]}
    ap = ActivePerception(small_model, actions, settings=RecognitionSettings(n_samples=K))
    cache = ap.caches(3)[0]
    cache.add(_obs(small_data, 9))
    d = ap.decide(cache, ["a", "b", "c"], DECISION_MC)
    # same modality, same recognitions, same virtual observations (seeded by the modalities): exactly equal
    assert d.estimates["a"] == d.estimates["b"] and set(d.tied) >= {"a", "b"} and d.action == "a"
    d2 = ap.decide(cache, ["b", "a", "c"], DECISION_MC, costs={"a": 2.0, "b": 2.0, "c": 5.0})
    assert set(d2.tied) >= {"a", "b"} and d2.action == "b"  # equal costs: the first candidate
    # equal gains at different costs are no tie: per unit cost the cheaper one leads, exactly paired
    d3 = ap.decide(cache, ["a", "b", "c"], DECISION_MC, costs={"a": 2.0, "b": 1.0, "c": 5.0})
    assert d3.tied == () and d3.action == "b"
    # a band wide enough to tie everything: the cheapest is chosen, whatever its gain
    wide = AdaptiveMC(k_min=None, max_draws=2, z=1e3, z_stop=1e3)
    d4 = ap.decide(cache, ["a", "b", "c"], wide, costs={"a": 1.0, "b": 1.0, "c": 0.9})
    assert d4.tied == ("a", "b", "c") and d4.best == "a" and d4.action == "c"
    d5 = ap.decide(cache, ["c", "b", "a"], wide)
    assert d5.tied == ("c", "b", "a") and d5.best == "b" and d5.action == "c"  # no costs: the first candidate
    no_rule = ap.decide(cache, ["b", "a", "c"], AdaptiveMC(k_min=None, max_draws=16, break_ties=False))
    assert no_rule.action == no_rule.best == "b"  # the first of exactly equal estimates
    # through a session: the first draws differ (the session's own stream), the tie remains
    s = Session(small_model, _obs(small_data, 9), actions=actions, settings=RecognitionSettings(n_samples=K), random_state=3)
    sug = s.suggest()
    assert set(sug.tied) >= {"a", "b"} and sug.action == "a"
    assert s.result().ties == {0: sug.tied}
    res, single, _ = plan(ap, {}, cache=cache, random_state=1, method="greedy")
    assert res.ties[0][:2] == ("a", "b") and res.sequence[0] == "a" and single["a"].n_samples == DECISION_MC.max_draws * K


def test_mean_over_draws_and_its_error_include_the_spread(small_model, small_data):
    ap = ActivePerception(small_model, settings=RecognitionSettings(n_samples=K))
    cache = ap.caches(0)[0]
    cache.add(_obs(small_data, 0))
    d = ap.decide(cache, ["m2", "m3", "m4", "m5"], DECISION_MC)
    refined = [a for a, n in d.draws.items() if n > 1]
    assert refined
    mods = frozenset(["m1"])
    for a in refined:
        vals, ses = [], []
        for r in range(d.draws[a]):  # the documented seeds reproduce every draw
            rec = cache(mods) if r == 0 else cache.redraw(mods, r)
            rng = np.random.default_rng([0, 1 + set_code(small_model.modalities_, mods), r,
                                         1 + set_code(small_model.modalities_, [a])])
            e = ap.members[0].set_gain(rec, [a], random_state=rng)
            vals.append(e.value)
            ses.append(e.stderr)
        n = len(vals)
        between = np.std(vals, ddof=1) / math.sqrt(n)
        within = math.sqrt(sum(x * x for x in ses)) / n
        est = d.estimates[a]
        assert est.value == pytest.approx(np.mean(vals), abs=1e-12)
        assert est.stderr == pytest.approx(max(between, within), rel=1e-12)
        assert est.stderr >= between and est.n_samples == n * K
    # the draws are independent recognitions: different chains, same observation
    assert not np.array_equal(cache.redraw(mods, 1).samples, cache(mods).samples)
    assert cache.redraw(mods, 1) is cache.redraw(mods, 1)


def test_same_seed_same_decision_bit_for_bit(small_model, small_data):
    def run():
        s = Session(small_model, _obs(small_data, 0), settings=RecognitionSettings(n_samples=K), random_state=7)
        return s, s.suggest()

    s1, a = run()
    _, b = run()
    assert a.to_dict() == b.to_dict()
    replay = Session.from_json(small_model, s1.to_json())
    assert replay.suggest().to_dict() == a.to_dict()


def test_one_recognition_is_the_highest_estimate(small_model, small_data):
    for mc in (None, AdaptiveMC(k_min=None)):
        s = Session(small_model, _obs(small_data, 0), settings=RecognitionSettings(n_samples=K), random_state=2, mc=mc)
        sug = s.suggest()
        assert sug.tied == () and sug.action == max(sug.gains, key=lambda a: sug.gains[a].value)
        assert all(e.n_samples == K for e in sug.gains.values())
        assert not s._cache._redraws


def test_adaptive_mc_validation():
    for bad in (dict(max_draws=0), dict(max_draws=2.5), dict(k_min=1), dict(z_stop=0), dict(max_draws=True)):
        with pytest.raises(InputError):
            AdaptiveMC(**bad)
    assert DECISION_MC.decides and not AdaptiveMC().decides


@pytest.mark.parametrize("method", ["greedy", "lazy"])
def test_every_step_chooses_the_best_known_gain_or_a_tie_with_it(small_model, small_data, method):
    n_refined_later = 0
    for j in [0, 9, 60]:
        full = small_data.observation(j)
        s = Session(small_model, {"m1": full["m1"]}, method=method, settings=RecognitionSettings(n_samples=K), random_state=j)
        while True:
            sug = s.suggest()
            if sug.action is None:
                break
            known = {a: e.value for a, e in sug.gains.items()}
            if sug.gain is not None and len(known) > 1:
                top = max(known, key=known.get)  # stale bounds (lazy) included: they are upper bounds
                if sug.tied:
                    assert top in sug.tied and sug.action in sug.tied
                else:
                    assert known[sug.action] == known[top]
                n_refined_later += bool(s.history) and any(e.n_samples > K for e in sug.gains.values())
            s.observe(sug.action, {m: full[m] for m in s.actions[sug.action]})
    assert n_refined_later > 0  # later steps are refined too, not only the first


def test_plan_with_costs_refines_its_first_step_too(small_model, small_data):
    actions = {"a": ["m2"], "b": ["m2"], "c": ["m5"]}
    ap = ActivePerception(small_model, actions, settings=RecognitionSettings(n_samples=K))
    cache = ap.caches(3)[0]
    cache.add(_obs(small_data, 9))
    res, single, _ = plan(ap, {}, cache=cache, random_state=1, method="greedy", costs={"a": 1.0, "b": 1.0, "c": 1.0})
    assert res.ties[0][:2] == ("a", "b") and res.sequence[0] == "a"
    assert single["a"].n_samples == DECISION_MC.max_draws * K
    res0, single0, _ = plan(ap, {}, cache=cache, random_state=1, method="greedy", mc=None)
    assert res0.ties == {} and all(e.n_samples == K for e in single0.values())


def test_indifference_ties_close_gains_without_more_draws(small_model, small_data):
    import dataclasses

    ap = ActivePerception(small_model, settings=RecognitionSettings(n_samples=K))
    acts = ["m5", "m4", "m3", "m2"]  # m3 is best for the CLEAR objects: the order puts it third
    for j in CLEAR:
        cache = ap.caches(1)[0]
        cache.add(_obs(small_data, j))
        d0 = ap.decide(cache, acts, DECISION_MC)
        zero = ap.decide(cache, acts, dataclasses.replace(DECISION_MC, indifference=0.0))
        assert zero == d0  # the default margin changes nothing
        assert d0.action == "m3" and d0.tied == ()
        gaps = sorted(g for g, _ in d0.gaps.values())
        # a margin between the nearest and the next gap: the best and the nearest runner-up are tied, the first
        # of them in the action order is taken, and no more recognitions are drawn
        eps = 0.5 * (gaps[0] + gaps[1]) / d0.estimates["m3"].value  # a share of the best gain
        d1 = ap.decide(cache, acts, dataclasses.replace(DECISION_MC, indifference=eps))
        near = min(d0.gaps, key=lambda a: d0.gaps[a][0])
        assert set(d1.tied) == {"m3", near} and d1.action == min(d1.tied, key=acts.index)
        assert d1.draws == d0.draws and d1.best == "m3"
        # a margin above every gap ties them all; with costs the cheapest of the tied actions is taken
        costs = {a: 1.0 for a in acts}
        costs[acts[-1]] = 0.5
        d2 = ap.decide(cache, acts, dataclasses.replace(DECISION_MC, indifference=0.999))
        assert d2.tied == tuple(acts) and d2.action == "m5"
        d2c = ap.decide(cache, acts, dataclasses.replace(DECISION_MC, indifference=0.999), costs=costs)
        assert d2c.tied == tuple(acts) and d2c.action == "m2"
        # no tie rule, no practical ties
        d3 = ap.decide(cache, acts, dataclasses.replace(DECISION_MC, indifference=0.999, break_ties=False))
        assert d3.action == "m3" and d3.tied == ()
    with pytest.raises(InputError, match="indifference"):
        AdaptiveMC(indifference=-0.1)
    with pytest.raises(InputError, match="indifference"):
        AdaptiveMC(indifference=float("nan"))
    with pytest.raises(InputError, match="indifference"):
        AdaptiveMC(indifference=1.0)
