"""The simulated protocol on synthetic data (no ../shared needed): invariants, costs, stopping, adaptive MC, references."""

import json

import numpy as np
import pytest

from mhdp.active import ModelPerception, RecognitionSettings, kl_divergence
from mhdp.decision import AdaptiveMC
from mhdp.data import Dataset
from mhdp.errors import InputError
from mhdp.diagnostics import compare_adaptive_mc
from mhdp.selection import StopRule
from mhdp.protocol import evaluate, reference_categories

OBJECTS = list(range(0, 63, 7))  # pure and mixed objects


@pytest.fixture(scope="module")
def all_methods(small_model, small_data):
    return evaluate(small_model, small_data, ["m1"], ["greedy", "lazy", "random", "best", "worst", "average"],
                    settings=RecognitionSettings(n_samples=400), objects=OBJECTS, random_state=0)


def test_protocol_invariants(all_methods):
    r = all_methods
    assert r.candidates == ["m2", "m3", "m4", "m5"] and r.reference_rule == "labels"  # the model keeps its labels
    for m in r.methods:
        e = r[m]
        assert len(e.kl) == 5 and len(e.accuracy) == 5 and len(e.kl_per_object) == len(OBJECTS)
        assert set(e.ig_evaluations) == {"mean", "sd", "per_object"}
        # everyone starts from the same m1-only state and ends in the full-information state
        assert e.kl[0] == pytest.approx(r["greedy"].kl[0])
        assert e.kl[-1] == pytest.approx(0.0, abs=1e-12)
    for step in range(5):
        assert r["best"].kl[step] <= r["average"].kl[step] + 1e-12 <= r["worst"].kl[step] + 2e-12
        assert r["best"].kl[step] <= r["greedy"].kl[step] + 1e-12
    assert r["greedy"].ig_evaluations["mean"] == 10  # 4 + 3 + 2 + 1
    assert r["lazy"].ig_evaluations["mean"] < 10
    assert r["random"].ig_evaluations["mean"] == 0
    for seq, gains, ties in zip(r["greedy"].sequences, r["greedy"].gains, r["greedy"].ties):
        if 0 in ties:  # a statistical tie: the tie rule chose the first of the tied actions (no costs)
            assert seq[0] == ties[0][0] and set(ties[0]) <= set(gains[0])
        else:
            assert seq[0] == max(gains[0], key=gains[0].get)
    assert 0 <= r["greedy"].tie_rule_share <= 1
    doc = r.to_json()
    json.dumps(doc, allow_nan=False)  # strict JSON
    assert set(doc) >= {"greedy", "lazy", "best", "methods", "objects", "object_seeds", "wall"}
    assert "IG evals" in r.to_text()


def test_greedy_beats_random_and_worst(all_methods):
    area = {m: sum(all_methods[m].kl) for m in all_methods.methods}
    assert area["greedy"] < area["average"] < area["worst"]
    assert area["lazy"] < area["worst"]
    assert area["greedy"] < area["random"]


def test_same_seed_same_result(small_model, small_data):
    a = evaluate(small_model, small_data, ["m1"], ["lazy"], settings=RecognitionSettings(n_samples=200), objects=[1, 2], random_state=3).to_json()
    b = evaluate(small_model, small_data, ["m1"], ["lazy"], settings=RecognitionSettings(n_samples=200), objects=[1, 2], random_state=3).to_json()
    a.pop("wall"), b.pop("wall")
    assert a == b


def test_time_budget_is_never_exceeded(small_model, small_data):
    costs = {"m2": 30.0, "m3": 30.0, "m4": 40.0, "m5": 20.0}
    r = evaluate(small_model, small_data, ["m1"], ["greedy", "lazy", "random"], settings=RecognitionSettings(n_samples=300), costs=costs, stop=StopRule(time_budget=60.0),
                 objects=OBJECTS[:5], random_state=0)
    for m in ("greedy", "lazy", "random"):
        for seq in r[m].sequences:
            assert sum(costs[a] for a in seq) <= 60.0
        assert r[m].time[-1] <= 60.0
        vt = r[m].vs_time
        assert vt["time"][0] == 0.0 and len(vt["kl"]) == len(vt["time"])


def test_costs_reorder_by_gain_per_cost(small_model, small_data):
    """An action made very expensive waits until the cheap ones have (almost) nothing left to give."""
    costs = {"m2": 1000.0, "m3": 1.0, "m4": 1.0, "m5": 1.0}
    r = evaluate(small_model, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=300), costs=costs, objects=OBJECTS[:4], random_state=0)
    plain = evaluate(small_model, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=300), objects=OBJECTS[:4], random_state=0)
    assert any(s[0] == "m2" for s in plain["greedy"].sequences)  # without costs it is often the best first action
    for seq, gains in zip(r["greedy"].sequences, r["greedy"].gains):
        assert "m2" not in seq[:2]
        step = seq.index("m2")  # when taken, no cheap action was worth more per cost
        assert all(g / costs[a] <= gains[step]["m2"] / 1000.0 for a, g in gains[step].items())


def test_stopping_rules(small_model, small_data):
    r = evaluate(small_model, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=300), objects=OBJECTS, random_state=0)
    st = r["greedy"].stopping
    saved = [st["gain_below"][k]["actions_saved"] for k in sorted(st["gain_below"], key=float)]
    assert saved == sorted(saved)  # a higher threshold stops earlier
    assert st["run_to_end"]["actions_saved"] == 0.0
    conf = [st["confidence_above"][k]["actions_saved"] for k in sorted(st["confidence_above"], key=float)]
    assert conf == sorted(conf, reverse=True)  # a stricter confidence stops later
    # the rules applied for real
    r2 = evaluate(small_model, small_data, ["m1"], ["greedy", "lazy"], settings=RecognitionSettings(n_samples=300), objects=[0, 4], stop=StopRule(gain=100.0),
                  random_state=0)
    assert all(len(s) == 0 for m in ("greedy", "lazy") for s in r2[m].sequences)
    r3 = evaluate(small_model, small_data, ["m1"], ["random"], settings=RecognitionSettings(n_samples=300), objects=[0, 4], stop=StopRule(confidence=1e-9),
                  random_state=0)
    assert all(len(s) == 0 for s in r3["random"].sequences)


@pytest.mark.slow
def test_joint_ig_beats_separate_modalities_on_bundled_actions():
    """Where an action's two modalities are redundant, adding their single IGs overrates it."""
    from mhdp.datasets import bundled_actions
    from mhdp.model import MHDP

    kl1 = {"joint": [], "sum": []}
    tap_first = []
    for seed in range(3):
        ds = bundled_actions(random_state=seed)
        m = MHDP(n_iter=150, random_state=seed, split_merge=0).fit(ds)  # the bundled experiment's setting
        for rule in kl1:
            r = evaluate(m, ds, ["start"], ["greedy"], actions=ds.actions, settings=RecognitionSettings(n_samples=400), combine=rule, random_state=seed)
            kl1[rule].append(r["greedy"].kl[1])
            if rule == "sum":
                tap_first.append(np.mean([s[0] == "tap" for s in r["greedy"].sequences]))
    assert np.mean(tap_first) > 0.8  # summed, the redundant pair looks twice as good
    for j, s in zip(kl1["joint"], kl1["sum"]):
        assert j <= s + 0.02
    assert np.mean(kl1["joint"]) < 0.7 * np.mean(kl1["sum"])


def test_adaptive_mc_agrees_and_uses_fewer_samples(small_model, small_data):
    r = compare_adaptive_mc(small_model, small_data, ["m1"], methods=("lazy",), mc=AdaptiveMC(target_se=0.02, k_min=200),
                            settings=RecognitionSettings(n_samples=1600), objects=OBJECTS[:5], random_state=0)
    e = r["lazy"]
    assert e["decisions"] == 15
    assert e["share_same_as_fixed"] >= 0.6
    assert e["mean_samples_per_evaluation"] < 1600
    ev = evaluate(small_model, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=800), objects=[0, 1], mc=AdaptiveMC(0.05, k_min=100),
                  random_state=0)
    assert ev["greedy"].ig_samples_per_object < 10 * 800


def test_adaptive_mc_comparison_of_an_ensemble(small_model, small_data):
    from mhdp.model import MHDP

    def untimed(r):
        return {k: ({x: y for x, y in v.items() if "seconds" not in x and "time" not in x} if isinstance(v, dict) else v)
                for k, v in r.items() if k != "n_models"}

    kw = dict(methods=("lazy",), mc=AdaptiveMC(target_se=0.02, k_min=200), settings=RecognitionSettings(n_samples=800), objects=OBJECTS[:3],
              random_state=0)
    one = compare_adaptive_mc(small_model, small_data, ["m1"], **kw)
    ens1 = compare_adaptive_mc([small_model], small_data, ["m1"], **kw)
    assert one["n_models"] == ens1["n_models"] == 1 and untimed(one) == untimed(ens1)   # an ensemble of one is the model
    other = MHDP(n_iter=100, random_state=7, split_merge=0).fit(small_data)
    two = compare_adaptive_mc([small_model, other], small_data, ["m1"], **kw)
    e = two["lazy"]
    assert two["n_models"] == 2 and e["decisions"] == one["lazy"]["decisions"] == 9
    for k in ("share_same_as_fixed", "share_fixed_rerun_same", "share_fixed_new_chain_same",
              "share_adaptive_within_2se_of_best"):
        assert 0.0 <= e[k] <= 1.0
    assert e["regret_fixed"] >= 0.0 and e["regret_adaptive"] >= 0.0
    assert untimed(two) != untimed(one)


def test_adaptive_mc_reaches_the_target_or_uses_everything(small_model, small_data):
    ap = ModelPerception(small_model, settings=RecognitionSettings(n_samples=2000), random_state=0)
    rec = ap.recognize(ap.prepare(small_data.observation(14, ["m1"]), 0), prepared=True)
    est = ap.adaptive_gain(rec, ["m3"], AdaptiveMC(target_se=0.05, k_min=200))
    assert est.stderr <= 0.05 or est.n_samples == 2000
    settled = ap.adaptive_gain(rec, ["m3"], AdaptiveMC(target_se=1e-9, k_min=200), threshold=est.value + 10.0)
    assert settled.n_samples < 2000  # far from the threshold: settled at once


def _test_set(data, idx, ids=None, labels=True, drop=None):
    counts = {m: data.counts[m][idx].copy() for m in data.modalities}
    if drop is not None:
        j, m = drop
        counts[m][j] = 0
    return Dataset(data.modalities, counts, ids or [data.object_ids[j] for j in idx],
                   data.labels[idx] if labels else None, source="test")


def test_reference_categories_never_by_position(small_model, small_data):
    idx = [5, 3, 1]
    shuffled = _test_set(small_data, idx, labels=False)
    ref, rule = reference_categories(small_model, shuffled, "auto")
    assert rule == "twins" and ref.tolist() == small_model.training_argmax_[idx].tolist()
    renamed = _test_set(small_data, idx, ids=["a", "b", "c"], labels=False)
    with pytest.raises(InputError, match="no reference"):
        reference_categories(small_model, renamed, "auto")
    with pytest.raises(InputError, match="twins"):
        reference_categories(small_model, renamed, "twins")
    with pytest.raises(InputError, match="labels"):
        reference_categories(small_model, renamed, "labels")


def test_missing_modality_is_never_revealed(small_model, small_data):
    """An object lacking a modality: its final state is what it has (KL 0 at the end), the others unchanged."""
    test = _test_set(small_data, [0, 1, 2], drop=(1, "m3"))
    r = evaluate(small_model, test, ["m1"], ["greedy", "best"], settings=RecognitionSettings(n_samples=300), random_state=0)
    assert "m3" not in r["greedy"].sequences[1] and len(r["greedy"].sequences[1]) == 3
    assert r["greedy"].kl_per_object[1][-1] == pytest.approx(0.0, abs=1e-12)
    assert r["best"].kl_per_object[1][-1] == pytest.approx(0.0, abs=1e-12)
    missing_start = _test_set(small_data, [0, 1], drop=(0, "m1"))
    with pytest.raises(InputError, match="object01.*no 'm1'"):
        evaluate(small_model, missing_start, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=100))


@pytest.mark.parametrize("kwargs, needle", [
    (dict(initial=["m1"], methods=[]), "at least one method"),
    (dict(initial=["m1"], methods=["magic"]), "unknown method"),
    (dict(initial=["m1"], methods=["greedy", "greedy"]), "twice"),
    (dict(initial=["zz"], methods=["greedy"]), "unknown initial modality"),
    (dict(initial=["m1", "m2", "m3", "m4", "m5"], methods=["greedy"]), "nothing to choose"),
    (dict(initial=["m1"], methods=["greedy"], costs={"m2": 1.0}), "no cost given"),
    (dict(initial=["m1"], methods=["greedy"], costs={"zz": 1.0}), "unknown action"),
    (dict(initial=["m1"], methods=["greedy"], seeds=0), "seeds"),
])
def test_bad_protocol_arguments(small_model, small_data, kwargs, needle):
    with pytest.raises(InputError, match=needle):
        evaluate(small_model, small_data, settings=RecognitionSettings(n_samples=100), objects=[0], **kwargs)


def test_labels_are_kept_and_map_test_labels_to_categories(small_model, small_data, tmp_path):
    from mhdp.model import MHDP

    assert np.array_equal(small_model.training_labels_, small_data.labels)
    loaded = MHDP.load(small_model.save(tmp_path / "m.npz"))
    assert np.array_equal(loaded.training_labels_, small_data.labels)
    idx = [0, 10, 50]
    test = _test_set(small_data, idx, ids=["x", "y", "z"])
    ref, rule = reference_categories(loaded, test, "auto")
    assert rule == "labels"
    for r, j in zip(ref, idx):  # the category holding most training objects of the object's label
        members = small_model.training_argmax_[small_data.labels == small_data.labels[j]]
        assert r == np.bincount(members).argmax()
    odd = Dataset(test.modalities, test.counts, test.object_ids, np.array([99, -1, 0]), source="t")
    ref, _ = reference_categories(loaded, odd, "labels")
    assert ref[0] == small_model.n_categories_ and ref[1] == -1  # unseen label -> not-yet-seen; no label -> never right
    r = evaluate(loaded, test, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=200), random_state=0)
    assert r.reference_rule == "labels" and r.reference == reference_categories(loaded, test)[0].tolist()


def test_label_posterior_reference_scores_the_most_probable_label(small_model, small_data):
    from mhdp.labels import label_table

    idx = [0, 4, 10, 33, 50, 61]
    test = _test_set(small_data, idx, ids=[f"t{j}" for j in idx])
    ref, rule = reference_categories(small_model, test, "label-posterior")
    table = label_table(small_model)
    assert rule == "label-posterior" and list(table.labels[ref]) == list(small_data.labels[idx])
    odd = Dataset(test.modalities, test.counts, test.object_ids, np.array([99, -1, 0, 1, 2, 3]), source="t")
    assert list(reference_categories(small_model, odd, "label-posterior")[0][:2]) == [-1, -1]
    r = evaluate(small_model, test, ["m1"], ["greedy", "random"], settings=RecognitionSettings(n_samples=200), random_state=0,
                 reference="label-posterior", mc=None)
    # every action taken at the end: the accuracy is that of the full posterior's most probable label
    want = np.mean([np.argmax(np.asarray(p) @ table.prob) == k for p, k in zip(r.full_posterior, ref)])
    assert r["greedy"].accuracy[-1] == pytest.approx(want)
    assert r["random"].accuracy[-1] == pytest.approx(want)
    assert r.reference == ref.tolist() and "label-posterior" in r.to_text()
    cat = evaluate(small_model, test, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=200), random_state=0, mc=None)
    assert cat["greedy"].kl == r["greedy"].kl  # the reference changes the score, never the decisions


# ------------------------------------------------------------------ information_calibration
def _halves(d):
    idx = np.arange(d.n_objects)

    def sub(mask):
        return Dataset(d.modalities, {m: d.counts[m][mask] for m in d.modalities},
                       [d.object_ids[i] for i in idx[mask]], d.labels[mask])

    return sub(idx % 2 == 0), sub(idx % 2 == 1)


def test_information_calibration_on_objects_that_follow_the_model():
    """Held-out objects of the synthetic recipe (multinomial draws from class emissions, what the model assumes):
    the realised KL is an unbiased draw of the information gain, so the means agree within their standard errors."""
    from mhdp import synthetic
    from mhdp.model import MHDP
    from mhdp.diagnostics import information_calibration

    train, test = _halves(synthetic(n_pure=6, n_mixed=0, objects_per_class=20, n_modalities=4, random_state=0))
    model = MHDP(n_iter=100, random_state=0).fit(train)
    r = information_calibration(model, test, ["m1"], settings=RecognitionSettings(n_samples=1000), random_state=0)
    assert set(r["actions"]) == {"m2", "m3", "m4"} and len(r["objects"]) == test.n_objects
    for a, v in r["actions"].items():
        assert v["n"] == test.n_objects
        se = np.hypot(v["predicted_se"], v["realised_se"])
        assert abs(v["realised"] - v["predicted"]) <= 4 * se, (a, v)
        assert v["ratio"] == pytest.approx(v["realised"] / v["predicted"])
        assert v["accuracy_after"] >= r["accuracy_before"]      # every modality here is informative
    assert 0.0 <= r["top_agreement"] <= 1.0


def test_information_calibration_is_the_hand_computation(small_model, small_data):
    from mhdp._validation import check_random_state, spawn_seed
    from mhdp.labels import label_table
    from mhdp.diagnostics import information_calibration

    objs = [3, 7]
    r = information_calibration(small_model, small_data, ["m1"], settings=RecognitionSettings(n_samples=300), objects=objs, random_state=5)
    ap = ModelPerception(small_model, settings=RecognitionSettings(n_samples=300, n_chains=4, burn_in=100))
    rng = check_random_state(5)
    table = label_table(small_model)
    pred, real, acc = {}, {}, {}
    base = spawn_seed(rng)  # one draw; object j gets base + j (the seeds of evaluate)
    for j in objs:
        seed = base + j
        cache = ap.cache(seed)
        cache.add(small_data.observation(j))
        r0 = cache(frozenset(["m1"]))
        for i, a in enumerate(["m2", "m3", "m4", "m5"]):
            pred.setdefault(a, []).append(ap.set_gain(r0, [a], random_state=np.random.default_rng([seed, i])).value)
            r1 = cache(frozenset(["m1", a]))
            real.setdefault(a, []).append(kl_divergence(r1.posterior, r0.posterior))
            acc.setdefault(a, []).append(float(table.predict(r1) == small_data.labels[j]))
    for a, v in r["actions"].items():
        assert v["predicted"] == pytest.approx(np.mean(pred[a]), rel=1e-12)
        assert v["realised"] == pytest.approx(np.mean(real[a]), rel=1e-12)
        assert v["accuracy_after"] == np.mean(acc[a])
    # labels: the label posterior's KL; no labels on the test side: no accuracy
    lab = information_calibration(small_model, small_data, ["m1"], settings=RecognitionSettings(n_samples=300, target="labels"), objects=objs, random_state=5)
    assert lab["target"] == "labels" and all(v["realised"] >= 0 for v in lab["actions"].values())
    import dataclasses
    unlabelled = dataclasses.replace(small_data, labels=None)
    u = information_calibration(small_model, unlabelled, ["m1"], settings=RecognitionSettings(n_samples=300), objects=objs, random_state=5)
    assert u["accuracy_before"] is None and all(v["accuracy_after"] is None for v in u["actions"].values())
    with pytest.raises(InputError, match="unknown initial modality"):
        information_calibration(small_model, small_data, ["zz"])
