"""The robot's ask/tell loop: Session against the protocol, persistence, deviations, stopping, threads."""

import threading

import numpy as np
import pytest

from mhdp.active import RecognitionSettings
from mhdp.errors import InputError
from mhdp.protocol import evaluate
from mhdp.selection import StopRule
from mhdp.session import STOP_REASONS, Session

OBJ = 9


def run(session, full, limit=None):
    seq = []
    while limit is None or len(seq) < limit:
        sug = session.suggest()
        if sug.action is None:
            return seq, sug
        session.observe(sug.action, {m: full[m] for m in session.actions[sug.action]})
        seq.append(sug.action)
    return seq, None


@pytest.mark.parametrize("method", ["greedy", "lazy", "random"])
def test_session_makes_the_protocols_choices(small_model, small_data, method):
    r = evaluate(small_model, small_data, ["m1"], [method], settings=RecognitionSettings(n_samples=300), objects=[OBJ, 2], random_state=4)
    full = small_data.observation(OBJ)
    s = Session(small_model, {"m1": full["m1"]}, method=method, settings=RecognitionSettings(n_samples=300), random_state=r.object_seeds[0][0])
    seq, last = run(s, full)
    assert seq == r[method].sequences[0]
    assert s.n_evaluations == r[method].ig_evaluations["per_object"][0]
    assert last.reason == "no_actions" and s.remaining == []
    np.testing.assert_allclose(s.posterior, r.full_posterior[0])
    assert s.category == int(np.argmax(r.full_posterior[0]))


def test_suggestion_contents_and_reuse(small_model, small_data):
    full = small_data.observation(OBJ)
    s = Session(small_model, {"m1": full["m1"]}, method="greedy", settings=RecognitionSettings(n_samples=300), random_state=1)
    a = s.suggest()
    assert s.suggest() is not a and s.suggest() == a  # computed once per step
    assert s.n_evaluations == 4
    assert a.action in ("m2", "m3", "m4", "m5") and a.gain == max(e.value for e in a.gains.values())
    assert set(a.gains) == {"m2", "m3", "m4", "m5"} and all(e.stderr > 0 for e in a.gains.values())
    assert a.stderr == a.gains[a.action].stderr and a.reason is None
    post = s.posterior
    assert post.shape == (small_model.n_categories_ + 1,) and abs(post.sum() - 1) < 1e-9
    d = a.to_dict()
    assert d["action"] == a.action and set(d["gains"]) == set(a.gains)


def test_to_json_resumes_the_same_session(small_model, small_data):
    full = small_data.observation(OBJ)
    s = Session(small_model, {"m1": full["m1"]}, method="lazy", settings=RecognitionSettings(n_samples=300), random_state=2)
    run(s, full, limit=2)
    text = s.to_json()
    t = Session.from_json(small_model, text)
    np.testing.assert_array_equal(t.posterior, s.posterior)
    assert t.history == s.history and t.spent == s.spent
    # and it goes on identically
    assert run(t, full)[0] == run(s, full)[0]
    with pytest.raises(InputError, match="not an mhdp session"):
        Session.from_json(small_model, "[1, 2]")
    other = small_model.__class__(n_iter=3, random_state=9).fit(small_data)
    with pytest.raises(InputError, match="another model"):
        Session.from_json(other, text)


def test_the_robot_may_take_another_action(small_model, small_data):
    full = small_data.observation(OBJ)
    for method in ("greedy", "lazy"):
        s = Session(small_model, {"m1": full["m1"]}, method=method, settings=RecognitionSettings(n_samples=300), random_state=3)
        sug = s.suggest()
        other = next(a for a in ("m2", "m3", "m4", "m5") if a != sug.action)
        s.observe(other, {other: full[other]})
        nxt = s.suggest()
        assert nxt.action != other and other not in nxt.gains
        assert s.history == [other]
        seq, last = run(s, full)
        assert sorted([other, *seq]) == ["m2", "m3", "m4", "m5"]
    s = Session(small_model, {"m1": full["m1"]}, settings=RecognitionSettings(n_samples=200), random_state=3)
    s.observe("m3", {"m3": full["m3"]})  # before any suggestion
    assert "m3" not in s.suggest().gains
    with pytest.raises(InputError, match="taken already"):
        s.observe("m3", {"m3": full["m3"]})
    with pytest.raises(InputError, match="unknown action"):
        s.observe("zz", {})
    with pytest.raises(InputError, match="yields"):
        s.observe("m2", {"m4": full["m4"]})


@pytest.mark.parametrize("kwargs, reason, n", [
    (dict(stop=StopRule(gain=100.0)), "stop_gain", 0),
    (dict(stop=StopRule(confidence=1e-9)), "stop_confidence", 0),
    (dict(stop=StopRule(budget=2)), "budget", 2),
    (dict(costs={"m2": 1.0, "m3": 1.0, "m4": 1.0, "m5": 1.0}, stop=StopRule(time_budget=1.0)), "budget", 1),
])
def test_stop_reasons(small_model, small_data, kwargs, reason, n):
    full = small_data.observation(OBJ)
    s = Session(small_model, {"m1": full["m1"]}, method="lazy", settings=RecognitionSettings(n_samples=200), random_state=0, **kwargs)
    seq, last = run(s, full)
    assert last.action is None and last.reason == reason and reason in STOP_REASONS and len(seq) == n
    if seq != ["m2", "m3", "m4", "m5"]:  # after a stop the robot may still act: the belief updates
        a = next(x for x in ("m2", "m3", "m4", "m5") if x not in seq)
        before = s.posterior
        s.observe(a, {a: full[a]})
        assert s.history[-1] == a and not np.array_equal(before, s.posterior)


def test_bundled_actions_and_costs(small_model, small_data):
    full = small_data.observation(OBJ)
    acts = {"shake": ["m2", "m3"], "hit": ["m4"], "look": ["m5"]}
    s = Session(small_model, {"m1": full["m1"]}, actions=acts, costs={"shake": 2.0, "hit": 1.0, "look": 1.0}, settings=RecognitionSettings(n_samples=200))
    sug = s.suggest()
    assert set(sug.gains) == {"shake", "hit", "look"}
    s.observe(sug.action, {m: full[m] for m in acts[sug.action]})
    assert s.spent == {"shake": 2.0, "hit": 1.0, "look": 1.0}[sug.action]
    with pytest.raises(InputError, match="lacks modality"):
        s.observe([a for a in acts if a != sug.action][0], {})


def test_bad_sessions(small_model, small_data):
    with pytest.raises(InputError, match="unknown modality"):
        Session(small_model, {"zz": [1, 2]})
    with pytest.raises(InputError, match="unknown selection method"):
        Session(small_model, {"m1": small_data.counts["m1"][0]}, method="magic")


def test_separate_sessions_in_threads_match_serial(small_model, small_data):
    objs = [1, 5, 9, 13]
    serial = [run(Session(small_model, {"m1": small_data.counts["m1"][j]}, method="lazy", settings=RecognitionSettings(n_samples=200), random_state=j),
                  small_data.observation(j))[0] for j in objs]
    out = {}

    def work(j):
        out[j] = run(Session(small_model, {"m1": small_data.counts["m1"][j]}, method="lazy", settings=RecognitionSettings(n_samples=200), random_state=j),
                     small_data.observation(j))[0]

    threads = [threading.Thread(target=work, args=(j,)) for j in objs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [out[j] for j in objs] == serial


def test_recognize_plan_and_a_session_give_the_same_posterior(small_model, small_data):
    """One object, one seed, one set of recognition settings: the same posterior whichever asks."""
    from mhdp.active import ActivePerception
    from mhdp.session import plan

    settings = RecognitionSettings(n_samples=300, n_resamples=3)
    ap = ActivePerception(small_model, settings=settings)
    obs = small_data.observation(OBJ, ["m1", "m2"])
    for seed in (0, 7):
        rec = ap.recognize(obs, random_state=seed)
        _, _, planned = plan(ap, obs, StopRule(budget=1), random_state=seed, mc=None)
        s = Session(small_model, obs, settings=settings, random_state=seed, mc=None)
        np.testing.assert_array_equal(rec.posterior, planned.posterior)
        np.testing.assert_array_equal(rec.posterior, s.posterior)
        np.testing.assert_array_equal(rec.samples, s.recognition.samples)
    assert not np.array_equal(ap.recognize(obs, 0).posterior, ap.recognize(obs, 7).posterior)  # the seed matters
