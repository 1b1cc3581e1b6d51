"""Active perception on a fitted model: IG of actions, the per-object recognition cache, planning, objectives."""

import numpy as np
import pytest

from mhdp.active import ActivePerception, ModelPerception, RecognitionCache, RecognitionSettings, kl_divergence
from mhdp.selection import StopRule
from mhdp.session import plan
from mhdp.errors import InputError
from mhdp.infogain import information_gain
from mhdp.objectives import AdaptiveObjective


def test_kl_divergence():
    p = np.array([0.5, 0.5, 0.0])
    assert kl_divergence(p, p) == pytest.approx(0.0, abs=1e-12)
    assert kl_divergence(p, [0.9, 0.1, 0.0]) > 0
    assert np.isfinite(kl_divergence([1.0, 0.0], [0.0, 1.0]))


def test_informative_modalities_have_more_ig(fitted_synthetic, synthetic_small):
    """Planted: modality 2 (Dirichlet 0.4, peaked) is far more informative than modality 20 (7.6, flat)."""
    ap = ActivePerception(fitted_synthetic, settings=RecognitionSettings(n_samples=1000), random_state=0)
    wins = 0
    objs = range(0, 42, 6)
    for j in objs:
        g = ap.gains(synthetic_small.observation(j, ["m1"]), ["m2", "m20"])
        wins += g["m2"].value > g["m20"].value
        for e in g.values():
            assert e.value >= -3 * e.stderr and e.stderr > 0
    assert wins == len(objs)


def test_set_gain_is_the_estimator_on_recognition_samples(small_model, small_data):
    # K = 600 over 4 chains: the model's batches (5 per chain = 20) differ from the estimator's default (isqrt(600) = 24)
    ap = ModelPerception(small_model, settings=RecognitionSettings(n_samples=600, calibrate=False), random_state=0)
    rec = ap.recognize(small_data.observation(3, ["m1"]), random_state=1)
    a = ap.set_gain(rec, ["m2", "m3"], random_state=5)
    m = small_model
    args = (rec.samples, [m.emissions_["m2"], m.emissions_["m3"]], [m.n_features("m2"), m.n_features("m3")])
    b = information_gain(*args, n_samples=None, random_state=5, n_batches=5 * rec.n_chains)
    assert a.value == b.value and a.stderr == b.stderr
    c = information_gain(*args, n_samples=None, random_state=5)
    assert c.value == a.value and c.stderr != a.stderr  # the batches are the model's, not the default


def test_joint_action_yields_several_modalities(small_model, small_data):
    ap = ModelPerception(small_model, actions={"pair": ("m2", "m3"), "m2": ("m2",), "m3": ("m3",)}, settings=RecognitionSettings(n_samples=1000), random_state=0)
    rec = ap.recognize(small_data.observation(10, ["m1"]), random_state=2)
    joint = ap.set_gain(rec, ["pair"], random_state=3)
    single = [ap.set_gain(rec, [a], random_state=3) for a in ("m2", "m3")]
    for s in single:  # IG is monotone: the pair is worth at least either modality
        assert joint.value > s.value - 3 * (joint.stderr + s.stderr)
    with pytest.raises(InputError, match="unknown modality"):
        ActivePerception(small_model, actions={"bad": ("zz",)})


def test_plan_picks_the_best_single_action(small_model, small_data):
    ap = ActivePerception(small_model, settings=RecognitionSettings(n_samples=500), random_state=0)
    obs = small_data.observation(20, ["m1"])
    res, single, rec = plan(ap, obs, StopRule(budget=3), method="greedy", random_state=4)
    assert len(res.sequence) == 3 and len(set(res.sequence)) == 3
    assert res.sequence[0] == max(single, key=lambda a: single[a].value)
    res_lazy, _, _ = plan(ap, obs, StopRule(budget=3), method="lazy", random_state=4)
    assert res_lazy.sequence[0] == res.sequence[0]
    assert res_lazy.n_evaluations <= res.n_evaluations
    with pytest.raises(InputError, match="nothing to plan"):
        plan(ap, small_data.observation(20), StopRule(budget=1))


def test_recognition_cache_resamples_each_modality_once_and_order_free(small_model, small_data):
    from mhdp.model import MHDP
    from mhdp.representation import Representation

    m = MHDP(n_iter=20, random_state=0, representation=Representation(resample={"m1": 12, "m2": 7})).fit(small_data)
    ap = ModelPerception(m, settings=RecognitionSettings(n_samples=200, calibrate=False), random_state=0)
    full = small_data.observation(4)
    a = ap.cache(11)
    a.add(full)
    b = ap.cache(11)
    b.add({"m2": full["m2"]})
    b.add({k: v for k, v in full.items() if k != "m2"})
    assert a.observed["m1"].sum() == 12 and a.observed["m2"].sum() == 7 and a.observed["m3"].sum() == 30
    for k in full:  # each modality's resample does not depend on when it arrives
        np.testing.assert_array_equal(a.observed[k], b.observed[k])
    key = frozenset(["m1", "m2"])
    assert a(key) is a(key)  # kept
    np.testing.assert_array_equal(a(key).samples, b(key).samples)  # seeded per set
    assert not np.array_equal(a(frozenset(["m1"])).samples, a(key).samples[:, :])
    with pytest.raises(InputError, match="observed already"):
        a.add({"m1": full["m1"]})
    with pytest.raises(InputError, match="not been observed"):
        ap.cache(1)(frozenset(["m1"]))


def test_resamples_are_pooled_and_widen_the_error(small_data):
    """R resamples: the recognition pools K / R samples of each; the plan says how often its choice wins per resample."""
    from mhdp.model import MHDP
    from mhdp.representation import Representation

    m = MHDP(n_iter=30, random_state=0, representation=Representation(resample={k: 5 for k in small_data.modalities})).fit(small_data)
    one = ActivePerception(m, settings=RecognitionSettings(n_samples=400), random_state=0)
    four = ActivePerception(m, settings=RecognitionSettings(n_samples=400, n_resamples=4), random_state=0)
    obs = small_data.observation(0, ["m1"])
    c1, c4 = one.caches(3)[0], four.caches(3)[0]
    c1.add(obs)
    c4.add(obs)
    r1, r4 = c1(["m1"]), c4(["m1"])
    assert r1.samples.shape[0] == 400 and r4.samples.shape[0] == 400 and r4.n_chains == 16
    np.testing.assert_array_equal(c4.resamples[0]["m1"], c1.observed["m1"])
    assert len({tuple(s["m1"]) for s in c4.resamples}) > 1  # the resamples differ
    parts = c4.per_resample(["m1"])
    assert len(parts) == 4 and all(p.samples.shape[0] == 100 for p in parts)
    np.testing.assert_allclose(np.mean([p.posterior for p in parts], axis=0), r4.posterior)
    from mhdp.active import resample_agreement
    from mhdp.session import plan

    res, single, rec = plan(four, obs, StopRule(budget=1), cache=c4, random_state=0)
    share = resample_agreement(four.members[0], c4, res.sequence[0], list(single), random_state=0)
    assert share in (0.0, 0.25, 0.5, 0.75, 1.0)
    assert resample_agreement(one.members[0], c1, res.sequence[0], list(single)) == 1.0
    with pytest.raises(InputError, match="multiple of n_resamples"):
        ActivePerception(m, settings=RecognitionSettings(n_samples=402, n_resamples=4))


def test_adaptive_objective_reveals_through_a_callback(small_model, small_data):
    from mhdp.selection import select

    ap = ActivePerception(small_model, settings=RecognitionSettings(n_samples=200), random_state=0)
    full = small_data.observation(5)
    calls = []

    def robot(action, modalities):
        calls.append(action)
        return {m: full[m] for m in modalities}

    obj = AdaptiveObjective(ap, {"m1": full["m1"]}, robot, candidates=["m2", "m3", "m4"], random_state=0)
    res = select(obj, "greedy", StopRule(budget=2))
    assert calls == res.sequence and len(calls) == 2
    assert set(obj.observed) == {"m1", *calls}
    assert 0 < obj.confidence() <= 1
    with pytest.raises(InputError, match="lacks modality"):
        AdaptiveObjective(ap, {"m1": full["m1"]}, lambda a, ms: {}, random_state=0).commit("m2")
    with pytest.raises(InputError, match="combine"):
        AdaptiveObjective(ap, {"m1": full["m1"]}, {}, combine="magic")


def test_effective_features_see_overdispersion_and_nothing_else(small_model, small_data):
    """Multinomial data: N_eff ~ N. Histograms that vary more than the categories allow: N_eff well below N."""
    from mhdp.active import effective_features
    from mhdp.data import Dataset
    from mhdp.model import MHDP

    eff = effective_features(small_model)
    for m in small_model.modalities_:
        assert 0.7 * small_model.n_features(m) <= eff[m] <= small_model.n_features(m)
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(6), 10)
    theta = rng.dirichlet(np.full(8, 0.5), size=6)
    # each object draws its own proportions around its class (Dirichlet with concentration 20), then 200 features
    own = np.stack([rng.dirichlet(20 * theta[k]) for k in labels])
    over = Dataset(("a",), {"a": np.stack([rng.multinomial(200, p) for p in own])}, None, labels)
    m = MHDP(n_iter=60, random_state=0).fit(over)
    n_eff = effective_features(m)["a"]
    # Dirichlet-multinomial: N (1 + c) / (N + c) = 19 with c = 20 against the true classes; the fitted categories
    # split the classes somewhat and absorb part of the spread, so the estimate is larger, but far below N
    assert n_eff < 0.5 * m.n_features("a")
    ap = ModelPerception(m, settings=RecognitionSettings(n_samples=200, calibrate=True), random_state=0)
    assert ap.features["a"] == n_eff and ap.prepare({"a": over.counts["a"][0]})["a"].sum() == n_eff
