"""Hostile session state: Session.from_json on crafted states, and observations a session must refuse.

Every crafted state gets one InputError starting "not an mhdp session state:" (or naming the other model) and
naming the part at fault; nothing else escapes, and nothing runs before the state is checked.
"""

import copy
import json

import numpy as np
import pytest

from mhdp.active import RecognitionSettings
from mhdp.errors import InputError
from mhdp.session import MAX_WORK, Session, session_work

K = 200


@pytest.fixture(scope="module")
def model(fitted_synthetic):
    return fitted_synthetic


@pytest.fixture(scope="module")
def obj(synthetic_small):
    return {m: synthetic_small.counts[m][3] for m in synthetic_small.modalities}


@pytest.fixture(scope="module")
def state(model, obj):
    """A valid saved state: start on m1, a suggestion, then m2 observed."""
    s = Session(model, {"m1": obj["m1"]}, settings=RecognitionSettings(n_samples=K), random_state=4)
    s.suggest()
    s.observe("m2", {"m2": obj["m2"]})
    return json.loads(s.to_json())


def test_the_valid_state_resumes(model, state):
    s = Session.from_json(model, json.dumps(state))
    assert s.history == ["m2"]


def _set(*path, value):
    def f(d):
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return f


def _del(*path):
    def f(d):
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]
    return f


def _log(fn):
    def f(d):
        fn(d["log"])
    return f


OBS2 = 3  # the index of ["observe", "m2", counts] in the log: [initial, suggest, observe m2]

STATE_CASES = [
    # (name, mutation of the state's dict, message)
    ("unknown top key", _set("extra", value=1), "the state: unknown keys ['extra']"),
    ("missing log", _del("log"), "missing key 'log'"),
    ("missing seed", _del("seed"), "missing key 'seed'"),
    ("wrong format", _set("format", value="other"), "not a session"),
    ("format version", _set("format_version", value=3), "session format 3 is not supported"),
    ("model not a string", _set("model", value=5), "model must be the model's fingerprint"),
    ("seed negative", _set("seed", value=-1), "seed must be an integer >= 0"),
    ("seed beyond 63 bits", _set("seed", value=2**64), "seed must be an integer <= 9223372036854775807"),
    ("seed a string", _set("seed", value="4"), "seed must be an integer"),
    ("seed a float", _set("seed", value=4.0), "seed must be an integer"),
    ("params not an object", _set("params", value=[1]), "params must be an object"),
    ("params unknown key", _set("params", "zzz", value=1), "params: unknown keys ['zzz']"),
    ("params missing mc", _del("params", "mc"), "params: missing key 'mc'"),
    ("method unknown", _set("params", "method", value="best"), "params.method must be one of"),
    ("method a list", _set("params", "method", value=["greedy"]), "params.method must be one of"),
    ("combine unknown", _set("params", "combine", value=[1]), "params.combine must be one of"),
    ("actions empty", _set("params", "actions", value={}), "params.actions must map"),
    ("actions a string", _set("params", "actions", value={"a": "m1"}), "params.actions must map"),
    ("actions empty list", _set("params", "actions", value={"a": []}), "params.actions must map"),
    ("actions unknown modality", _set("params", "actions", value={"a": ["zz"]}), "unknown modality 'zz'"),
    ("costs not an object", _set("params", "costs", value="x"), "params.costs must be null or map"),
    ("cost not a number", _set("params", "costs", value={"m2": "x"}), "params.costs['m2'] must be a number"),
    ("costs unknown action", _set("params", "costs", value={"zz": 1.0}), "costs name unknown action 'zz'"),
    ("stop not an object", _set("params", "stop", value=3), "params.stop must be an object"),
    ("stop unknown key", _set("params", "stop", "x", value=1), "params.stop: unknown keys ['x']"),
    ("stop missing key", _del("params", "stop", "gain"), "params.stop: missing key 'gain'"),
    ("stop confidence 7", _set("params", "stop", "confidence", value=7), "params.stop.confidence must be <= 1"),
    ("stop confidence negative", _set("params", "stop", "confidence", value=-0.5), "params.stop.confidence must be >= 0"),
    ("stop budget huge", _set("params", "stop", "budget", value=10**12), "params.stop.budget must be an integer <= 1000000"),
    ("stop budget float", _set("params", "stop", "budget", value=1.5), "params.stop.budget must be an integer"),
    ("stop gain a string", _set("params", "stop", "gain", value="x"), "params.stop.gain must be a number"),
    ("stop time budget negative", _set("params", "stop", "time_budget", value=-1), "params.stop.time_budget must be >= 0"),
    ("settings not an object", _set("params", "settings", value=None), "settings must be an object"),
    ("settings unknown key", _set("params", "settings", "speed", value=1), "settings: unknown keys ['speed']"),
    ("settings missing key", _del("params", "settings", "n_chains"), "settings: missing key 'n_chains'"),
    ("burn_in 1e12", _set("params", "settings", "burn_in", value=10**12), "burn_in must be an integer <="),
    ("burn_in 1e6", _set("params", "settings", "burn_in", value=10**6), "Gibbs sweeps"),
    ("n_chains x burn_in", _set("params", "settings", "burn_in", value=10**6), "the limit is 20,000,000"),
    ("n_samples beyond the cap", _set("params", "settings", "n_samples", value=10**7), "n_samples must be an integer <= 1000000"),
    ("n_chains a string", _set("params", "settings", "n_chains", value="4"), "settings.n_chains must be an integer"),
    ("burn_in negative", _set("params", "settings", "burn_in", value=-1), "settings.burn_in must be an integer >= 0"),
    ("burn_in a float", _set("params", "settings", "burn_in", value=1e12), "settings.burn_in must be an integer"),
    ("calibrate an int", _set("params", "settings", "calibrate", value=1), "settings.calibrate must be true or false"),
    ("target unknown", _set("params", "settings", "target", value="x"), "target must be one of"),
    ("target not a string", _set("params", "settings", "target", value=[1]), "settings.target must be a string"),
    ("n_resamples not a divisor", _set("params", "settings", "n_resamples", value=3), "multiple of n_resamples"),
    ("mc not an object", _set("params", "mc", value=[1]), "mc must be an object"),
    ("mc unknown key", _set("params", "mc", "speed", value=1), "mc: unknown keys ['speed']"),
    ("mc missing key", _del("params", "mc", "z"), "mc: missing key 'z'"),
    ("mc max_draws huge", _set("params", "mc", "max_draws", value=10**6), "max_draws <= 1024"),
    ("mc z a string", _set("params", "mc", "z", value="x"), "mc.z must be a number"),
    ("mc z infinite", _set("params", "mc", "z", value=float("inf")), "not valid JSON"),
    ("mc break_ties an int", _set("params", "mc", "break_ties", value=1), "mc.break_ties must be true or false"),
    ("mc k_min 1", _set("params", "mc", "k_min", value=1), "mc.k_min must be an integer >= 2"),
    ("log not a list", _set("log", value={"a": 1}), "log must be a non-empty list"),
    ("log empty", _set("log", value=[]), "log must be a non-empty list"),
    ("log too long", _log(lambda log: log.extend([["suggest"]] * 100)), "a session on 20 actions writes at most 42"),
    ("log starts with a suggestion", _log(lambda log: log.insert(0, ["suggest"])), "log[0] must be the initial observation"),
    ("log starts with an action", _set("log", 0, 1, value="m2"), "log[0] must be the initial observation"),
    ("initial counts null", _set("log", 0, 2, value=None), "log[0] must be the initial observation"),
    ("entry not a list", _set("log", 1, value="suggest"), "log[1] must be"),
    ("entry empty", _set("log", 1, value=[]), "log[1] must be"),
    ("entry of unknown kind", _set("log", 1, value=["dance"]), "log[1] must be"),
    ("entry kind not a string", _set("log", 1, value=[["suggest"]]), "log[1] must be"),
    ("suggest with extras", _set("log", 1, value=["suggest", 1]), "a suggest entry is"),
    ("truncated observe", _log(lambda log: log[2].pop()), "an observe entry is"),
    ("observe with extras", _log(lambda log: log[2].append(1)), "an observe entry is"),
    ("action not a string", _set("log", 2, 1, value=5), "log[2]: the action must be a string"),
    ("counts not an object", _set("log", 2, 2, value=[1, 2]), "log[2] counts must be an object"),
    ("counts negative", _set("log", 2, 2, value={"m2": [-1, 2]}), "negative count"),
    ("counts beyond int64", _set("log", 2, 2, value={"m2": [2**63, 0]}), "add up to more than"),
    ("counts adding beyond int64", _set("log", 2, 2, value={"m2": [2**62, 2**62]}), "add up to more than"),
    ("counts floats", _set("log", 2, 2, value={"m2": [1.0, 2.0]}), "must be a list of integer counts"),
    ("counts a string", _set("log", 2, 2, value={"m2": "12"}), "must be a list of integer counts"),
    ("initial counts of an unknown modality", _set("log", 0, 2, value={"zz": [1]}), "zz"),
    ("initial counts of the wrong length", _set("log", 0, 2, value={"m1": [1, 2]}), "m1"),
    ("counts of another modality", _set("log", 2, 2, value={"m3": [1]}), "log[2]: action 'm2' yields ['m2'], not 'm3'"),
    ("unknown action", _set("log", 2, 1, value="zz"), "log[2]: unknown action 'zz'"),
    ("action taken twice", _log(lambda log: log.append(copy.deepcopy(log[2]))), "log[3]: action 'm2' has been taken already"),
    ("initial modality observed again", _log(lambda log: log.append(["observe", "m1", None])),
     "log[3]: action 'm1' yields only modalities observed already"),
    ("initial modality's counts again", _log(lambda log: log.append(["observe", "m1", {"m1": [1, 2, 3]}])),
     "log[3]: action 'm1' yields only modalities observed already"),
]


@pytest.mark.parametrize("name, mutate, message", STATE_CASES, ids=[c[0] for c in STATE_CASES])
def test_crafted_state_is_one_clear_error(model, state, name, mutate, message):
    doc = copy.deepcopy(state)
    mutate(doc)
    with pytest.raises(InputError) as exc:
        Session.from_json(model, json.dumps(doc))
    text = str(exc.value)
    assert text.startswith("not an mhdp session state: "), text
    assert message in text, text


TEXT_CASES = [
    ("not JSON", "{", "not valid JSON"),
    ("deeply nested", "[" * 100_000 + "]" * 100_000, "not valid JSON"),
    ("an integer of 5,000 digits", '{"format": "mhdp-session", "seed": 1' + "0" * 5000 + "}", "not valid JSON"),
    ("NaN", '{"format": "mhdp-session", "seed": NaN}', "not valid JSON"),
    ("a list", "[1, 2]", "not a session"),
    ("bytes", b'{"format": "mhdp-session"}', "JSON text"),
    ("None", None, "JSON text"),
]


@pytest.mark.parametrize("name, text, message", TEXT_CASES, ids=[c[0] for c in TEXT_CASES])
def test_state_text_that_is_not_a_state(model, name, text, message):
    with pytest.raises(InputError) as exc:
        Session.from_json(model, text)
    assert str(exc.value).startswith("not an mhdp session state: ") and message in str(exc.value), str(exc.value)


def test_another_models_state_is_refused(model, state):
    doc = copy.deepcopy(state)
    doc["model"] = "0" * 16
    with pytest.raises(InputError, match="another model"):
        Session.from_json(model, json.dumps(doc))


def test_the_work_limit_is_checked_before_anything_runs_and_can_be_lifted(model, state):
    doc = copy.deepcopy(state)
    doc["params"]["settings"]["burn_in"] = 40
    text = json.dumps(doc)
    with pytest.raises(InputError, match="the limit is 1,000"):
        Session.from_json(model, text, max_work=1000)
    s = Session.from_json(model, text, max_work=None)
    assert s.history == ["m2"]
    # 16 draws x (4 chains x 40 burn-in sweeps + 200 samples)
    assert session_work(s.perceiver, s._objective.mc) == 16 * (4 * 40 + K) < MAX_WORK


# ---------------------------------------------------------------- a modality is observed once

def _session(model, obj, **kw):
    actions = {"m1": ["m1"], "m2": ["m2"], "m3": ["m3"], "m12": ["m1", "m2"]}
    return Session(model, {"m1": obj["m1"]}, actions=actions, settings=RecognitionSettings(n_samples=K),
                   random_state=2, **kw)


OBSERVE_CASES = [
    # (name, [(action, counts modalities or None)] before, the refused (action, modalities), message)
    ("the initial modality's action with its counts", [], ("m1", ["m1"]), "action 'm1' yields only modalities observed already"),
    ("the initial modality's action without counts", [], ("m1", None), "action 'm1' yields only modalities observed already"),
    ("an action of an observed and a new modality, other counts of the observed one", [], ("m12", ["m1*", "m2"]),
     "modality 'm1' is observed already with other counts"),
    ("an action of an observed and a new modality, counts of the observed one of another length", [],
     ("m12", ["m1+", "m2"]), "modality 'm1' is observed already with other counts"),
    ("an action whose modalities an earlier one observed", [("m2", ["m2"])], ("m12", ["m2"]),
     "action 'm12' yields only modalities observed already"),
    ("an action taken twice", [("m2", ["m2"])], ("m2", ["m2"]), "action 'm2' has been taken already"),
    ("an unknown action", [], ("zz", ["m2"]), "unknown action 'zz'"),
    ("an action that is not a string", [], (["m2"], ["m2"]), "unknown action ['m2']"),
    ("counts of a modality the action does not yield", [], ("m2", ["m3"]), "action 'm2' yields ['m2'], not 'm3'"),
    ("no counts for a new modality", [], ("m2", None), "lacks modality 'm2'"),
    ("counts not a mapping", [], ("m2", "x"), "counts must map"),
]


def _counts(obj, m):
    """obj's counts of m; "m1*": other counts of m1 (one more in the first bin), "m1+": one bin more."""
    c = np.asarray(obj[m[:2]])
    if m.endswith("*"):
        return c + np.eye(len(c), dtype=c.dtype)[0]
    if m.endswith("+"):
        return np.append(c, 0)
    return c


@pytest.mark.parametrize("name, before, refused, message", OBSERVE_CASES, ids=[c[0] for c in OBSERVE_CASES])
def test_an_observation_is_refused_and_changes_nothing(model, obj, name, before, refused, message):
    s = _session(model, obj)
    for a, mods in before:
        s.observe(a, {m: obj[m] for m in mods})
    history, spent, post = list(s.history), s.spent, s.posterior
    action, mods = refused
    counts = mods if mods is None or isinstance(mods, str) else {m[:2]: _counts(obj, m) for m in mods}
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")):
        s.observe(action, counts)
    assert s.history == history and s.spent == spent
    np.testing.assert_array_equal(s.posterior, post)
    # the session goes on
    s.observe("m3", {"m3": obj["m3"]})
    assert s.history == history + ["m3"]


@pytest.mark.parametrize("given", [["m2"], ["m1", "m2"]], ids=["the new one's counts", "both, the observed one's as before"])
def test_an_action_of_an_observed_and_a_new_modality_takes_the_new_ones_counts(model, obj, given):
    s = _session(model, obj)
    s.observe("m12", {m: np.array(obj[m]).tolist() for m in given})
    assert s.history == ["m12"] and set(s.observed_modalities) == {"m1", "m2"} and s.spent == 1.0
    same = Session(model, {"m1": obj["m1"], "m2": obj["m2"]}, settings=RecognitionSettings(n_samples=K), random_state=2)
    np.testing.assert_array_equal(s.posterior, same.posterior)  # the same recognition of {m1, m2}
    r = Session.from_json(model, s.to_json())
    assert r.history == ["m12"]
    np.testing.assert_array_equal(r.posterior, s.posterior)
