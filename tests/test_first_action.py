"""A first action from nothing observed: recognition of nothing is the prior of a new object's category, its
information gain is I(k; X^a) under that prior (checked by enumeration), and sessions, plan, evaluate, serve,
the CLI and the Gymnasium environment start from nothing observed."""

import io
import itertools
import json

import numpy as np
import pytest
from scipy.stats import multinomial

from mhdp.active import ActivePerception, RecognitionSettings
from mhdp.cli import main
from mhdp.data import Dataset
from mhdp.model import MHDP
from mhdp.protocol import evaluate
from mhdp.selection import StopRule
from mhdp.serve import serve
from mhdp.session import Session, plan

K = 400


@pytest.fixture(scope="module")
def tiny():
    """Two planted classes in two modalities of 3 bins and 3 features per object, nothing else."""
    rng = np.random.default_rng(0)
    y = np.repeat([0, 1], 12)
    theta = {"a": np.array([[0.8, 0.1, 0.1], [0.1, 0.1, 0.8]]), "b": np.array([[0.4, 0.3, 0.3], [0.3, 0.3, 0.4]])}
    counts = {m: np.stack([rng.multinomial(3, t[k]) for k in y]) for m, t in theta.items()}
    ds = Dataset(("a", "b"), counts, None, y)
    return MHDP.paper(n_iter=60, random_state=1).fit(ds), ds


def test_recognising_nothing_is_the_prior_of_a_new_objects_category(small_model):
    prior = small_model._prior / small_model._prior.sum()
    rec = small_model.recognize({}, 4000, random_state=3)
    assert rec.modalities == ()
    assert np.all((rec.samples == 0) | (rec.samples == 1)) and np.all(rec.samples.sum(axis=1) == 1)  # one-hot
    se = np.sqrt(prior * (1 - prior) / 4000)
    assert np.all(np.abs(rec.posterior - prior) <= 4 * se + 1e-12)
    again = small_model.recognize({}, 4000, random_state=3)
    np.testing.assert_array_equal(rec.samples, again.samples)  # same seed, same samples
    # in a batch the empty object takes no kernel run and its neighbours are what they are alone
    obs = {"m1": np.asarray(small_model.training_counts_["m1"][0])}
    alone = small_model.recognize_batch([obs], 200, random_state=9)[0]
    first = small_model.recognize_batch([obs, {}], 200, random_state=9)[0]
    np.testing.assert_array_equal(alone.samples, first.samples)


def _exact_mutual_information(prior, emissions, n):
    """I(k; X) for k ~ prior and X ~ Multinomial(n, emissions[k]), by enumerating every count vector."""
    d = emissions.shape[1]
    total = 0.0
    for x in itertools.product(range(n + 1), repeat=d):
        if sum(x) != n:
            continue
        px_k = np.array([multinomial.pmf(x, n, e) for e in emissions])
        px = float(prior @ px_k)
        total += float(np.sum(prior * px_k * np.log(np.where(px_k > 0, px_k / px, 1.0))))
    return total


@pytest.mark.parametrize("action", ["a", "b"])
def test_the_gain_of_a_first_action_is_the_mutual_information_under_the_prior(tiny, action):
    model, _ = tiny
    ap = ActivePerception(model, settings=RecognitionSettings(n_samples=20000, calibrate=False))
    rec = ap.recognize({}, random_state=0)
    est = ap.members[0].set_gain(rec, [action], random_state=1)
    prior = model._prior / model._prior.sum()
    exact = _exact_mutual_information(prior, model.emissions_[action], model.n_features(action))
    assert exact > 0.01
    assert abs(est.value - exact) <= 4 * est.stderr + 0.005, (est.value, est.stderr, exact)


def test_a_session_from_nothing_chooses_explores_and_resumes(tiny):
    model, ds = tiny
    s = Session(model, {}, settings=RecognitionSettings(n_samples=K), random_state=0)
    assert s.history == [] and s.observed_modalities == ()
    sug = s.suggest()
    assert sug.action == max(sug.gains, key=lambda a: sug.gains[a].value) == "a"  # the planted modality
    prior = s.posterior.copy()
    s.observe(sug.action, {"a": ds.counts["a"][0]})

    def entropy(p):
        return float(-np.sum(p[p > 0] * np.log(p[p > 0])))

    assert s.history == ["a"] and entropy(s.posterior) < entropy(prior) - 0.3  # the first action told something
    back = Session.from_json(model, s.to_json())
    assert back.history == s.history
    np.testing.assert_array_equal(back.posterior, s.posterior)


def test_plan_from_nothing_is_a_full_exploration_order_in_one_call(small_model):
    ap = ActivePerception(small_model, settings=RecognitionSettings(n_samples=K))
    res, single, rec = plan(ap, {}, StopRule())
    assert sorted(res.sequence) == sorted(ap.actions)  # every action, in the order the gains give
    assert set(single) == set(ap.actions)
    assert res.sequence[0] == max(single, key=lambda a: single[a].value)
    np.testing.assert_array_equal(rec.posterior, ap.recognize({}, random_state=0).posterior)


def test_evaluate_from_nothing(small_model, small_data):
    test = small_data.subset(objects=range(6))
    res = evaluate(small_model, test, [], ["greedy", "random"], settings=RecognitionSettings(n_samples=200))
    g = res["greedy"]
    assert len(g.kl) == len(small_model.modalities_) + 1 and g.kl[0] > g.kl[1] > 0 and g.kl[-1] == pytest.approx(0)
    assert res.initial == [] and "initial none" in res.to_text()


def test_serve_starts_from_nothing(small_model):
    out = io.StringIO()
    reqs = [{"op": "start", "id": 1}, {"op": "suggest", "id": 1}, {"op": "end", "id": 1}]
    serve(small_model, io.StringIO("".join(json.dumps(r) + "\n" for r in reqs)), out,
          settings=RecognitionSettings(n_samples=K))
    ans = [json.loads(line) for line in out.getvalue().splitlines()]
    assert all(a["ok"] for a in ans), ans
    assert ans[0]["history"] == [] and ans[1]["action"] in small_model.modalities_


def test_cli_plan_and_evaluate_from_nothing(tmp_path, small_model, small_data, capsys):
    from conftest import write_generic

    p = small_model.save(tmp_path / "m.npz")
    d = write_generic(tmp_path / "d", small_data.subset(objects=range(5)))
    one = tmp_path / "one"
    one.mkdir()
    np.savetxt(one / "m1.csv", small_data.counts["m1"][:1], fmt="%d", delimiter=",")
    assert main(["plan", str(p), str(one), "--observed", "none", "--budget", "9", "--samples", "200", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["observed"] == [] and sorted(doc["plan"]) == sorted(small_model.modalities_)
    assert main(["evaluate", str(p), str(d), "--observed", "none", "--methods", "greedy", "--samples", "100",
                 "--json", "-q"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["initial"] == [] and len(res["greedy"]["kl"]) == len(small_model.modalities_) + 1


def test_the_environment_starts_from_nothing(small_model, small_data):
    gym = pytest.importorskip("gymnasium", reason="gymnasium is not installed (pip install 'mhdp[gym]')")
    import mhdp.envs

    env = gym.make(mhdp.envs.ENV_ID, perceiver=small_model, dataset=small_data.subset(objects=range(3)), initial=[],
                   settings=RecognitionSettings(n_samples=200))
    ret, steps, info = mhdp.envs.run_episode(env, mhdp.envs.GreedyIGPolicy(env), seed=0)
    assert steps == len(small_model.modalities_) and np.isfinite(ret)
