"""Active perception on a fitted model: IG of actions, planning, the simulated protocol, the CLI."""

import json

import numpy as np
import pytest

from mhdp.active import ActivePerception, AdaptiveObjective, RecognitionCache, evaluate, kl_divergence, plan
from mhdp.cli import main
from mhdp.errors import InputError
from mhdp.infogain import information_gain


def test_kl_divergence():
    p = np.array([0.5, 0.5, 0.0])
    assert kl_divergence(p, p) == pytest.approx(0.0, abs=1e-12)
    assert kl_divergence(p, [0.9, 0.1, 0.0]) > 0
    assert np.isfinite(kl_divergence([1.0, 0.0], [0.0, 1.0]))


def test_informative_modalities_have_more_ig(fitted_synthetic, synthetic_small):
    """Planted: modality 2 (Dirichlet 0.4, peaked) is far more informative than modality 20 (7.6, flat)."""
    ap = ActivePerception(fitted_synthetic, n_samples=1000, random_state=0)
    wins = 0
    objs = range(0, 42, 6)
    for j in objs:
        g = ap.gains(synthetic_small.observation(j, ["m1"]), ["m2", "m20"])
        wins += g["m2"].value > g["m20"].value
        for e in g.values():
            assert e.value >= -3 * e.stderr and e.stderr > 0
    assert wins == len(objs)


def test_set_gain_is_the_estimator_on_recognition_samples(fitted_synthetic, synthetic_small):
    ap = ActivePerception(fitted_synthetic, n_samples=400, random_state=0)
    rec = ap.recognize(synthetic_small.observation(3, ["m1"]), random_state=1)
    a = ap.set_gain(rec, ["m2", "m3"], random_state=5)
    m = fitted_synthetic
    b = information_gain(rec.samples, [m.emissions_["m2"], m.emissions_["m3"]], [m.n_features("m2"), m.n_features("m3")],
                         n_samples=None, random_state=5)
    assert a.value == b.value and a.stderr == b.stderr


def test_joint_action_yields_several_modalities(fitted_synthetic, synthetic_small):
    ap = ActivePerception(fitted_synthetic, actions={"pair": ("m2", "m3"), "m2": ("m2",), "m3": ("m3",)}, n_samples=1000, random_state=0)
    rec = ap.recognize(synthetic_small.observation(10, ["m1"]), random_state=2)
    joint = ap.set_gain(rec, ["pair"], random_state=3)
    single = [ap.set_gain(rec, [a], random_state=3) for a in ("m2", "m3")]
    for s in single:  # IG is monotone: the pair is worth at least either modality
        assert joint.value > s.value - 3 * (joint.stderr + s.stderr)
    with pytest.raises(InputError, match="unknown modality"):
        ActivePerception(fitted_synthetic, actions={"bad": ("zz",)})


def test_plan_picks_the_best_single_action(fitted_synthetic, synthetic_small):
    ap = ActivePerception(fitted_synthetic, n_samples=500, random_state=0)
    obs = synthetic_small.observation(20, ["m1"])
    res, single, rec = plan(ap, obs, budget=3, method="greedy", random_state=4)
    assert len(res.sequence) == 3 and len(set(res.sequence)) == 3
    assert res.sequence[0] == max(single, key=lambda a: single[a].value)
    res_lazy, _, _ = plan(ap, obs, budget=3, method="lazy", random_state=4)
    assert res_lazy.sequence[0] == res.sequence[0]
    assert res_lazy.n_evaluations <= res.n_evaluations


def test_adaptive_objective_reveals_through_a_callback(fitted_synthetic, synthetic_small):
    from mhdp.selection import select

    ap = ActivePerception(fitted_synthetic, n_samples=200, random_state=0)
    full = synthetic_small.observation(5)
    calls = []

    def robot(action, modalities):
        calls.append(action)
        return {m: full[m] for m in modalities}

    obj = AdaptiveObjective(ap, {"m1": full["m1"]}, robot, candidates=["m2", "m3", "m4"], random_state=0)
    res = select(obj, "greedy", 2)
    assert calls == res.sequence and len(calls) == 2
    assert set(obj.observed) == {"m1", *calls}
    assert 0 < obj.confidence() <= 1


def test_recognition_cache_resamples_once(fitted_real, real_data_dir):
    from mhdp.data import load_dataset

    te = load_dataset(real_data_dir, split="test")
    ap = ActivePerception(fitted_real, n_samples=200, random_state=0)
    c = RecognitionCache(ap, te.observation(7), seed=3)
    assert c.full["v"].sum() == 100 and c.full["h"].sum() == 30
    assert c(frozenset(["v"])) is c(frozenset(["v"]))


@pytest.fixture(scope="module")
def exp1_eval(fitted_real, real_data_dir):
    from mhdp.data import load_dataset

    te = load_dataset(real_data_dir, split="test")
    return evaluate(fitted_real, te, ["v"], ["greedy", "lazy", "random", "best", "worst", "average"], n_samples=1000, random_state=0)


def test_evaluate_protocol_invariants(exp1_eval):
    r = exp1_eval
    for m in r["methods"]:
        e = r[m]
        assert len(e["kl"]) == 4 and len(e["accuracy"]) == 4 and len(e["kl_per_object"]) == 17
        assert set(e["ig_evaluations"]) == {"mean", "sd", "per_object"}
        # everyone starts from the same vision-only state and ends in the full-information state
        assert e["kl"][0] == pytest.approx(r["greedy"]["kl"][0])
        assert e["kl"][-1] == pytest.approx(0.0, abs=1e-12)
    for step in range(4):
        assert r["best"]["kl"][step] <= r["average"]["kl"][step] + 1e-12 <= r["worst"]["kl"][step] + 2e-12
        assert r["best"]["kl"][step] <= r["greedy"]["kl"][step] + 1e-12
    assert r["greedy"]["ig_evaluations"]["mean"] == 6  # 3 + 2 + 1
    assert r["lazy"]["ig_evaluations"]["mean"] < 6
    for seq, gains in zip(r["greedy"]["sequences"], r["greedy"]["gains"]):
        assert seq[0] == max(gains[0], key=gains[0].get)
    json.dumps(r)  # JSON-ready


def test_greedy_beats_random_and_worst(exp1_eval):
    r = exp1_eval
    area = {m: sum(r[m]["kl"]) for m in r["methods"]}
    assert area["greedy"] < area["average"] < area["worst"]
    assert area["lazy"] < area["worst"]


def test_cli_plan_and_evaluate(tmp_path, real_data_dir, capsys):
    model = tmp_path / "m.npz"
    assert main(["fit", str(real_data_dir), "-o", str(model), "--iterations", "80", "--seed", "2", "--resample", "paper", "-q"]) == 0
    files = sorted(str(p) for p in (real_data_dir / "test").glob("object08_*.csv"))
    assert main(["plan", str(model), *files, "--observed", "v", "--budget", "2", "--samples", "400", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["plan"]) == 2 and set(doc["information_gain"]) == {"as", "ah", "h"}
    out = tmp_path / "ev.json"
    assert main(["evaluate", str(model), str(real_data_dir / "test"), "--initial", "v", "--methods", "greedy,lazy,best",
                 "--samples", "200", "--json", str(out), "-q"]) == 0
    res = json.loads(out.read_text())
    for m in ("greedy", "lazy", "best"):
        assert {"kl", "kl_per_object", "accuracy", "sequences", "ig_evaluations"} <= set(res[m])
    assert main(["plan", str(model), *files, "--observed", "zz"]) == 2
    assert "unknown modality" in capsys.readouterr().err
    assert main(["evaluate", str(model), str(real_data_dir / "test"), "--initial", "v", "--methods", "magic"]) == 2
