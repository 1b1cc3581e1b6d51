"""Decisions averaged over several fitted models: mhdp.ensemble and Session(models, ...)."""

import math

import numpy as np
import pytest

from mhdp.active import ActivePerception, ModelPerception, RecognitionSettings, set_code
from mhdp.decision import DECISION_MC
from mhdp.ensemble import check_ensemble, ensemble_seeds, fit_ensemble
from mhdp.errors import InputError
from mhdp.model import MHDP
from mhdp.selection import StopRule
from mhdp.session import Session

OBJ = 9
K = 300
# the settings of the conftest's small_model: the first model of fit_ensemble(..., random_state=0) is that model
FIT = dict(n_iter=100, split_merge=0)


@pytest.fixture(scope="module")
def models(small_data, small_model):
    second = MHDP(random_state=ensemble_seeds(2, 0)[1], **FIT).fit(small_data)
    return [small_model, second]


def first_view(small_data, j=OBJ):
    full = small_data.observation(j)
    return full, {"m1": full["m1"]}


def test_fit_ensemble_is_reproducible_and_starts_with_the_seeds_model(small_data):
    kw = dict(n_iter=10, split_merge=0)
    a = fit_ensemble(small_data, 2, random_state=7, **kw)
    b = fit_ensemble(small_data, 2, random_state=7, **kw)
    single = MHDP(random_state=7, **kw).fit(small_data)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.category_counts_, y.category_counts_)
        for m in x.modalities_:
            np.testing.assert_array_equal(x.emissions_[m], y.emissions_[m])
    for m in single.modalities_:
        np.testing.assert_array_equal(a[0].emissions_[m], single.emissions_[m])
    assert a[1].random_state == ensemble_seeds(2, 7)[1] != 7
    assert any(not np.array_equal(a[0].emissions_[m], a[1].emissions_[m]) for m in a[0].modalities_)


def test_ensemble_seeds():
    s0, s1 = ensemble_seeds(4, 0), ensemble_seeds(4, 1)
    assert s0[0] == 0 and s1[0] == 1 and len(set(s0) | set(s1)) == 8  # no model shared between seeds
    assert ensemble_seeds(2, 0) == s0[:2]  # a smaller ensemble is the start of a larger one
    g1, g2 = ensemble_seeds(3, np.random.default_rng(5)), ensemble_seeds(3, np.random.default_rng(5))
    assert g1 == g2 and len(set(g1)) == 3
    for bad in (0, -1, 1.5):
        with pytest.raises(InputError):
            ensemble_seeds(bad, 0)


def test_an_ensemble_of_one_is_the_single_model(small_model, small_data):
    full, v = first_view(small_data)
    a = Session(small_model, v, settings=RecognitionSettings(n_samples=K), random_state=5)
    b = Session([small_model], v, settings=RecognitionSettings(n_samples=K), random_state=5)
    for _ in range(2):
        sa, sb = a.suggest(), b.suggest()
        assert sa == sb
        a.observe(sa.action, {m: full[m] for m in a.actions[sa.action]})
        b.observe(sb.action, {m: full[m] for m in b.actions[sb.action]})
    np.testing.assert_array_equal(a.posterior, b.posterior)
    assert a.to_json() == b.to_json()


def test_gains_are_the_mean_over_the_models(models, small_data):
    _, v = first_view(small_data)
    s = Session(models, v, settings=RecognitionSettings(n_samples=K), random_state=5, mc=None)
    assert s.seeds == tuple(ensemble_seeds(2, 5)) and s.models == tuple(models) and s.model is models[0]
    sug = s.suggest()
    per = [Session(m, v, settings=RecognitionSettings(n_samples=K), random_state=seed, mc=None).suggest() for m, seed in zip(models, s.seeds)]
    for a, est in sug.gains.items():
        vals = [p.gains[a].value for p in per]
        ses = [p.gains[a].stderr for p in per]
        assert est.value == pytest.approx(np.mean(vals), rel=1e-13, abs=1e-15)
        assert est.stderr == pytest.approx(math.sqrt(ses[0] ** 2 + ses[1] ** 2) / 2, rel=1e-13)
    means = {a: np.mean([p.gains[a].value for p in per]) for a in sug.gains}
    assert sug.action == max(means, key=means.get)
    # the per-model gains differ (else the test could not tell a mean from one model's value)
    assert all(per[0].gains[a].value != per[1].gains[a].value for a in sug.gains)


def test_refined_decisions_average_every_draw_of_every_model(models, small_data):
    """With near-ties refined, each action's gain is the mean over its draws of the mean over the models,
    recomputed here from the documented seeds of every draw."""
    found = None
    for j in range(small_data.n_objects):
        _, v = first_view(small_data, j)
        s = Session(models, v, settings=RecognitionSettings(n_samples=K), random_state=3)
        s.suggest()
        d = s._objective.decisions[0]
        if max(d.draws.values()) > 1:
            found = (v, s, d)
            break
    assert found is not None, "no object of the small problem had a near-tie"
    v, s, d = found
    singles = [Session(m, v, settings=RecognitionSettings(n_samples=K), random_state=seed, mc=None).suggest() for m, seed in zip(models, s.seeds)]
    mods = frozenset(v)
    for a, n in d.draws.items():
        per_draw = []
        for r in range(n):
            vals = []
            for c, (m, seed) in enumerate(zip(models, s.seeds)):
                if r == 0:
                    vals.append(singles[c].gains[a].value)
                    continue
                ap = ModelPerception(m, settings=RecognitionSettings(n_samples=K))
                cache = ap.cache(seed)
                cache.add(v)
                rng = np.random.default_rng([seed, 1 + set_code(m.modalities_, mods), r,
                                             1 + set_code(m.modalities_, ap.actions[a])])
                vals.append(ap.set_gain(cache.redraw(mods, r), [a], random_state=rng).value)
            per_draw.append(np.mean(vals))
        assert d.estimates[a].value == pytest.approx(np.mean(per_draw), rel=1e-12, abs=1e-14)
    sug = s.suggest()
    assert sug.action == d.action and all(sug.gains[a] == d.estimates[a] for a in d.estimates)


def test_observations_reach_every_model(models, small_data):
    full, v = first_view(small_data)
    s = Session(models, v, settings=RecognitionSettings(n_samples=K), random_state=5, method="lazy")
    sug = s.suggest()
    s.observe(sug.action, {m: full[m] for m in s.actions[sug.action]})
    for c, (m, seed) in enumerate(zip(models, s.seeds)):
        t = Session(m, v, settings=RecognitionSettings(n_samples=K), random_state=seed, method="lazy")
        t.suggest()
        t.observe(sug.action, {k: full[k] for k in t.actions[sug.action]})
        np.testing.assert_array_equal(s.posteriors[c], t.posterior)
    np.testing.assert_array_equal(s.posterior, s.posteriors[0])
    assert s._objective.confidence() == pytest.approx(np.mean([p.max() for p in s.posteriors]), rel=1e-15)
    assert s.suggest().action in s.remaining
    # persistence: the ensemble resumes on the same models, and refuses others
    t = Session.from_json(models, s.to_json())
    assert t.suggest() == s.suggest()
    for p, q in zip(t.posteriors, s.posteriors):
        np.testing.assert_array_equal(p, q)
    with pytest.raises(InputError, match="another model"):
        Session.from_json(models[:1], s.to_json())


def test_the_same_seed_gives_the_same_ensemble_session(models, small_data):
    _, v = first_view(small_data)
    a = Session(models, v, settings=RecognitionSettings(n_samples=K), random_state=8).suggest()
    b = Session(models, v, settings=RecognitionSettings(n_samples=K), random_state=8).suggest()
    c = Session(models, v, settings=RecognitionSettings(n_samples=K), random_state=9).suggest()
    assert a == b and a.gains != c.gains


def test_mismatched_models_raise(models, small_data):
    _, v = first_view(small_data)
    fewer = MHDP(n_iter=5, split_merge=0, random_state=0).fit(small_data.subset(modalities=["m1", "m2", "m3"]))
    with pytest.raises(InputError, match="model 1 of the ensemble has modalities"):
        Session([models[0], fewer], v, settings=RecognitionSettings(n_samples=K))
    with pytest.raises(InputError, match="modalities"):
        check_ensemble([models[0], fewer])
    with pytest.raises(InputError, match="at least one"):
        Session([], v, settings=RecognitionSettings(n_samples=K))
    with pytest.raises(InputError, match="not an MHDP"):
        check_ensemble([models[0], "model"])
    with pytest.raises(InputError, match="one recognition cache per model"):
        Session(models, ["m1"], settings=RecognitionSettings(n_samples=K), cache=ModelPerception(models[0], settings=RecognitionSettings(n_samples=K)).cache(0))
    with pytest.raises(InputError, match="cache 1 is not one of model 1"):
        Session(models, ["m1"], settings=RecognitionSettings(n_samples=K), cache=[ModelPerception(models[0], settings=RecognitionSettings(n_samples=K)).cache(c) for c in range(2)])


# ---------------------------------------------------------------------------
# The evaluation protocol on an ensemble (mhdp.protocol.evaluate(models, ...))
# ---------------------------------------------------------------------------

EVAL_OBJECTS = [2, OBJ]
EVAL_KW = dict(settings=RecognitionSettings(n_samples=200), objects=EVAL_OBJECTS, random_state=4)


def _doc(res):
    import json

    doc = res.to_json()
    doc.pop("wall")
    return json.dumps(doc, sort_keys=True, allow_nan=False)


@pytest.fixture(scope="module")
def ensemble_eval(models, small_data):
    from mhdp.protocol import evaluate

    return evaluate(models, small_data, ["m1"], ["greedy", "lazy", "random", "best"], **EVAL_KW)


def test_evaluate_on_an_ensemble_of_one_is_the_single_model(small_model, small_data):
    from mhdp.protocol import evaluate

    methods = ["greedy", "lazy", "random", "average"]
    one = evaluate([small_model], small_data, ["m1"], methods, **EVAL_KW)
    single = evaluate(small_model, small_data, ["m1"], methods, **EVAL_KW)
    assert one.n_models == single.n_models == 1 and _doc(one) == _doc(single)
    assert "ensemble" not in single.to_text()


def test_evaluate_decides_as_an_ensemble_session(models, small_data, ensemble_eval):
    r = ensemble_eval
    assert r.n_models == 2 and r.to_json()["n_models"] == 2 and "an ensemble of 2 models" in r.to_text()
    for oi, j in enumerate(EVAL_OBJECTS):
        full = small_data.observation(j)
        for method in ("greedy", "lazy"):
            s = Session(models, {"m1": full["m1"]}, method=method, settings=RecognitionSettings(n_samples=200), random_state=r.object_seeds[0][oi])
            seq = []
            while (sug := s.suggest()).action is not None:
                s.observe(sug.action, {m: full[m] for m in s.actions[sug.action]})
                seq.append(sug.action)
            assert seq == r[method].sequences[oi]
            assert s.n_evaluations == r[method].ig_evaluations["per_object"][oi]
        # scored on the first model: its full-information posterior, from the cache the session's first model uses
        np.testing.assert_array_equal(s.posterior, r.full_posterior[oi])
        assert r["greedy"].posteriors[oi][-1] == s.posteriors[0].tolist()


def test_evaluate_ensemble_decisions_differ_from_the_first_models(models, small_data, ensemble_eval):
    """The decisions are the ensemble's, not the first model's (else this test could not tell them apart)."""
    from mhdp.protocol import evaluate

    first = evaluate(models[0], small_data, ["m1"], ["greedy"], **EVAL_KW)
    gains_e = ensemble_eval["greedy"].gains[0][0]
    gains_1 = first["greedy"].gains[0][0]
    assert set(gains_e) == set(gains_1) and all(gains_e[a] != gains_1[a] for a in gains_e)
    # the exhaustive baselines score the first model's sets: the same with or without the other models
    assert first.full_posterior == ensemble_eval.full_posterior


def test_evaluate_ensemble_on_workers_is_the_serial_result(models, small_data, ensemble_eval):
    from mhdp.protocol import evaluate

    par = evaluate(models, small_data, ["m1"], ["greedy", "lazy", "random", "best"], workers=2, threads=1, **EVAL_KW)
    assert par.wall["workers"] == 2 and par.n_models == 2
    assert _doc(par) == _doc(ensemble_eval)


def test_evaluate_ensemble_on_ray_is_the_serial_result(models, small_data, ensemble_eval):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'mhdp[ray]')")
    from mhdp.protocol import evaluate

    if ray.is_initialized():
        pytest.skip("Ray is initialised already by another test")
    par = evaluate(models, small_data, ["m1"], ["greedy", "lazy", "random", "best"], workers=2, backend="ray",
                   **EVAL_KW)
    assert _doc(par) == _doc(ensemble_eval)


def test_evaluate_ensemble_label_posterior_is_the_averaged_one(models, small_data):
    """With reference="label-posterior" an ensemble is right when the argmax of its averaged label posterior is."""
    from mhdp.labels import label_table
    from mhdp.protocol import evaluate

    objects = [0, 4, 10, 33, 50, 61]
    r = evaluate(models, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=200), objects=objects, random_state=1,
                 reference="label-posterior", mc=None)
    values = label_table(models[0]).labels
    mismatch = 0
    for oi, j in enumerate(objects):
        full = small_data.observation(j)
        s = Session(models, {"m1": full["m1"]}, settings=RecognitionSettings(n_samples=200), random_state=r.object_seeds[0][oi], mc=None)
        want = []
        while True:
            lp = s.label_posterior
            want.append(float(max(lp, key=lp.get) == small_data.labels[j]))
            first = label_table(models[0]).posterior(s.posteriors[0])
            mismatch += values[int(np.argmax(first))] != max(lp, key=lp.get)  # the first model alone would say
            sug = s.suggest()
            if sug.action is None:
                break
            s.observe(sug.action, {m: full[m] for m in s.actions[sug.action]})
        assert r["greedy"].accuracy_per_object[oi] == want
        assert values[r.reference[oi]] == small_data.labels[j]
    assert mismatch > 0  # somewhere the first model's label posterior alone says otherwise: the test tells them apart


def test_evaluate_refuses_mismatched_ensembles(models, small_data):
    from mhdp.protocol import evaluate

    fewer = MHDP(n_iter=5, split_merge=0, random_state=0).fit(small_data.subset(modalities=["m1", "m2", "m3"]))
    with pytest.raises(InputError, match="model 1 of the ensemble has modalities"):
        evaluate([models[0], fewer], small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=100), objects=[0])
    with pytest.raises(InputError, match="at least one"):
        evaluate([], small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=100), objects=[0])


# ---------------------------------------------------------------------------
# Planning several actions over an ensemble (mhdp.session.plan(ActivePerception(models), ...))
# ---------------------------------------------------------------------------

CAND = ["m2", "m3", "m4", "m5"]
SETTINGS = RecognitionSettings(n_samples=K)


def _plan_parts(models, v, seed=0):
    ap = ActivePerception(models, settings=SETTINGS)
    caches = ap.caches(seed)
    for c in caches:
        c.add(v)
    return ap, caches


def _same_plan(a, b):
    (ra, sa, reca), (rb, sb, recb) = a, b
    assert ra.sequence == rb.sequence and ra.gains == rb.gains and ra.gain_errors == rb.gain_errors
    assert ra.chosen_gains == rb.chosen_gains and ra.n_evaluations == rb.n_evaluations and ra.ties == rb.ties
    assert sa == sb
    np.testing.assert_array_equal(reca.posterior, recb.posterior)


@pytest.mark.parametrize("method", ["greedy", "lazy"])
def test_plan_on_an_ensemble_of_one_is_plan(small_model, small_data, method):
    from mhdp.session import plan

    _, v = first_view(small_data)
    one = ActivePerception([small_model], settings=SETTINGS)
    ap = ActivePerception(small_model, settings=SETTINGS)
    _same_plan(plan(one, v, StopRule(budget=3), method, random_state=4), plan(ap, v, StopRule(budget=3), method, random_state=4))
    (ca,), (cb,) = _plan_parts([small_model], v, 2)[1], _plan_parts([small_model], v, 2)[1]
    _same_plan(plan(one, v, StopRule(budget=3), method, random_state=4, cache=[ca]), plan(ap, v, StopRule(budget=3), method, random_state=4, cache=cb))


def test_ensemble_plan_values_are_the_mean_of_the_models_values(models, small_data):
    import itertools

    from mhdp.objectives import PlanObjective

    _, v = first_view(small_data)
    ap, caches = _plan_parts(models, v, 3)
    ens = PlanObjective(ap, [c(c.observed) for c in caches], CAND, random_state=np.random.default_rng(10))
    rng = np.random.default_rng(10)  # the seeds of the models' parts are drawn in model order
    twins = [PlanObjective(ActivePerception(m, settings=SETTINGS), c(c.observed), CAND, random_state=rng)
             for m, c in zip(models, caches)]
    for L in range(1, len(CAND) + 1):
        for A in itertools.combinations(CAND, L):
            vals = [t.value(A) for t in twins]
            assert vals[0] != vals[1]  # the models differ: a mean cannot pass for one model's value
            assert ens.value(A) == pytest.approx(sum(vals) / 2, rel=1e-14, abs=1e-15)
            ses = [t.errors[frozenset(A)] for t in twins]
            assert ens.errors[frozenset(A)] == pytest.approx(math.sqrt(ses[0] ** 2 + ses[1] ** 2) / 2, rel=1e-14)
    assert ens.value([]) == 0.0


def test_plan_on_an_ensemble_follows_the_averaged_marginal_gains(models, small_data):
    """Greedy over plan(ActivePerception(models), ...) (mc=None): each step the best mean marginal gain, from the documented seeds."""
    from mhdp.session import plan
    from mhdp.objectives import PlanObjective

    _, v = first_view(small_data)
    ap, caches = _plan_parts(models, v, 3)
    res, single, rec = plan(ap, v, StopRule(budget=3), "greedy", random_state=5, cache=caches, mc=None)
    rng = np.random.default_rng(5)  # the objective draws its models' seeds from random_state in model order
    twins = [PlanObjective(ActivePerception(m, settings=SETTINGS), c(c.observed), CAND, random_state=rng)
             for m, c in zip(models, caches)]

    def mean(A):
        return sum(t.value(A) for t in twins) / len(twins)

    taken = []
    for step, a in enumerate(res.sequence):
        gains = {b: mean(taken + [b]) - mean(taken) for b in CAND if b not in taken}
        assert a == max(gains, key=gains.get)
        assert res.chosen_gains[step] == pytest.approx(gains[a], rel=1e-12, abs=1e-14)
        taken.append(a)
    assert len(res.sequence) == 3
    assert {a: e.value for a, e in single.items()} == pytest.approx({a: mean([a]) for a in CAND}, rel=1e-14)
    assert all(e.n_samples == 2 * K for e in single.values())
    np.testing.assert_array_equal(rec.posterior, caches[0](caches[0].observed).posterior)


def test_plan_on_an_ensemble_refines_the_first_action_by_the_averaged_gains(models, small_data):
    from mhdp.session import plan
    from mhdp.objectives import PlanObjective

    for j in range(small_data.n_objects):
        _, v = first_view(small_data, j)
        ap, caches = _plan_parts(models, v, j)
        res, single, _ = plan(ap, v, StopRule(budget=2), "lazy", random_state=j, cache=caches)
        twin_ap, twin_caches = _plan_parts(models, v, j)
        # draw 0 from the plan's own estimates (the objective's seeds), the others from the documented draws
        twin = PlanObjective(twin_ap, [c(c.observed) for c in twin_caches], CAND, random_state=np.random.default_rng(j),
                             caches=twin_caches)
        for a in CAND:
            twin.value([a])
        d = twin_ap.decide(twin_caches, CAND, DECISION_MC, first=[dict(t) for t in twin._terms])
        if max(d.draws.values()) > 1:
            break
    else:
        pytest.fail("no object of the small problem had a near-tie to refine")
    assert res.sequence[0] == d.action and tuple(res.ties.get(0, ())) == tuple(d.tied)
    assert {a: single[a] for a in d.estimates} == d.estimates


def test_plan_refuses_mismatched_ensembles(models, small_data):
    from mhdp.session import plan
    from mhdp.objectives import PlanObjective

    _, v = first_view(small_data)
    ap, caches = _plan_parts(models, v)
    with pytest.raises(InputError, match="one recognition cache per model"):
        plan(ap, v, StopRule(budget=2), cache=caches[:1])
    with pytest.raises(InputError, match="one recognition cache per model"):
        plan(ap, v, StopRule(budget=2), cache=caches[::-1])
    with pytest.raises(InputError, match="not an MHDP"):
        plan([models[0], "ap"], v, StopRule(budget=2))
    recs = [c(c.observed) for c in caches]
    with pytest.raises(InputError, match="one recognition per model"):
        PlanObjective(ap, recs[:1], CAND)
