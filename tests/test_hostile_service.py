"""Hostile requests to mhdp.serve: each gets one "ok": false answer with a clear message, and the server goes on.

Every case is a line (or lines) of requests, the answer expected for the hostile one, and a last request that
must still be answered "ok": true (nothing a client sends stops the other sessions).
"""

import io
import json

import pytest

from mhdp.active import RecognitionSettings
from mhdp.serve import MAX_ID, serve
from mhdp.session import Session

K = 200


@pytest.fixture(scope="module")
def model(fitted_synthetic):
    return fitted_synthetic


@pytest.fixture(scope="module")
def c(synthetic_small):
    return {m: synthetic_small.counts[m][5].tolist() for m in synthetic_small.modalities}


def _run(model, lines, **kw):
    out = io.StringIO()
    serve(model, io.StringIO("".join(l + "\n" for l in lines)), out, settings=RecognitionSettings(n_samples=K), **kw)
    return [json.loads(a) for a in out.getvalue().splitlines()]


def _start(c, rid=1, **extra):
    return json.dumps({"op": "start", "id": rid, "observe": {"m1": c["m1"]}, **extra})


def _state(model, c):
    s = Session(model, {"m1": c["m1"]}, settings=RecognitionSettings(n_samples=K), random_state=0)
    s.suggest()
    s.observe("m2", {"m2": c["m2"]})
    return json.loads(s.to_json())


def _crafted(path, value):
    def make(model, c):
        doc = _state(model, c)
        d = doc
        for k in path[:-1]:
            d = d[k]
        if value is KeyError:
            del d[path[-1]]
        else:
            d[path[-1]] = value
        return json.dumps({"op": "start", "id": 9, "state": json.dumps(doc)})
    return make


# (name, lines before, the hostile line (a string, or a function of (model, counts)), expected id, message)
CASES = [
    ("no op", [], '{"id": 1}', 1, 'the request has no "op"'),
    ("op null", [], '{"op": null, "id": 1}', 1, "unknown op None"),
    ("op a number", [], '{"op": 5, "id": 1}', 1, "unknown op 5"),
    ("op a huge string", [], json.dumps({"op": "x" * 100_000, "id": 1}), 1, "unknown op 'xxxx"),
    ("not an object", [], "[1, 2]", None, "a request must be a JSON object"),
    ("not JSON", [], "{op: start}", None, "not valid JSON"),
    ("deeply nested", [], "[" * 100_000, None, "not valid JSON"),
    ("NaN", [], '{"op": "posterior", "id": NaN}', None, "not valid JSON"),
    ("an id of 5,000 digits", [], '{"op": "posterior", "id": 1' + "0" * 5000 + "}", None, "not valid JSON"),
    ("an id of 4,000 digits", [], '{"op": "posterior", "id": 1' + "0" * 3999 + "}", None,
     "an integer \"id\" must fit int64, got an integer of 4000 digits"),
    ("an id beyond int64", [], json.dumps({"op": "posterior", "id": 2**63}), None, "an integer \"id\" must fit int64"),
    ("an id below int64", [], json.dumps({"op": "posterior", "id": -2**63 - 1}), None, "must fit int64"),
    ("a long string id", [], json.dumps({"op": "posterior", "id": "x" * (MAX_ID + 1)}), None,
     f"at most {MAX_ID} characters"),
    ("a float id", [], '{"op": "posterior", "id": 1.5}', None, 'needs an "id"'),
    ("a boolean id", [], '{"op": "posterior", "id": true}', None, 'needs an "id"'),
    ("no id", [], '{"op": "posterior"}', None, 'needs an "id"'),
    ("counts beyond int64", [], lambda m, c: json.dumps(
        {"op": "start", "id": 1, "observe": {"m1": [2**63] + c["m1"][1:]}}), 1, "add up to more than"),
    ("counts adding up beyond int64", [], lambda m, c: json.dumps(
        {"op": "start", "id": 1, "observe": {"m1": [2**62, 2**62] + c["m1"][2:]}}), 1, "add up to more than"),
    ("counts of 1e400", [], '{"op": "start", "id": 1, "observe": {"m1": [1e400]}}', 1, "must be a list of integer counts"),
    ("negative counts", [], '{"op": "start", "id": 1, "observe": {"m1": [-1]}}', 1, "negative count"),
    ("stop confidence 7", [], lambda m, c: _start(c, stop={"confidence": 7}), 1, "stop.confidence must be <= 1"),
    ("stop confidence negative", [], lambda m, c: _start(c, stop={"confidence": -1}), 1, "stop.confidence must be >= 0"),
    ("stop budget huge", [], lambda m, c: _start(c, stop={"budget": 10**30}), 1, "stop.budget must be an integer <= 1000000"),
    ("stop gain infinite", [], lambda m, c: _start(c).replace('"observe"', '"stop": {"gain": 1e400}, "observe"'), 1,
     "stop.gain must be a finite number"),
    ("stop time budget negative", [], lambda m, c: _start(c, stop={"time_budget": -2}), 1, "stop.time_budget must be >= 0"),
    ("stop unknown key", [], lambda m, c: _start(c, stop={"patience": 2}), 1, "stop: unknown keys ['patience']"),
    ("seed beyond 63 bits", [], lambda m, c: _start(c, seed=2**63), 1, "seed must be an integer <= 9223372036854775807"),
    ("seed of 5,000 digits", [], lambda m, c: _start(c).replace('"observe"', '"seed": 9' + "9" * 5000 + ', "observe"'), None,
     "not valid JSON"),
    ("n_samples beyond the cap", [], lambda m, c: _start(c, n_samples=10**7), 1, "n_samples must be an integer <= 1000000"),
    ("n_samples of 10^40", [], lambda m, c: _start(c, n_samples=10**40), 1, "n_samples must be an integer <= 1000000"),
    ("state not a string", [], '{"op": "start", "id": 9, "state": 5}', 9, "must be the string"),
    ("state not JSON", [], '{"op": "start", "id": 9, "state": "{"}', 9, "start: not an mhdp session state: not valid JSON"),
    ("state with an unknown key", [], _crafted(["hack"], 1), 9, "the state: unknown keys ['hack']"),
    ("state with burn_in 1e12", [], _crafted(["params", "settings", "burn_in"], 10**12), 9, "burn_in must be an integer <="),
    ("state with burn_in 1e6", [], _crafted(["params", "settings", "burn_in"], 10**6), 9, "Gibbs sweeps"),
    ("state with an unknown mc key", [], _crafted(["params", "mc", "turbo"], True), 9, "mc: unknown keys ['turbo']"),
    ("state with a non-list log entry", [], _crafted(["log", 1], "suggest"), 9, "log[1] must be"),
    ("state with a truncated log entry", [], _crafted(["log", 2], ["observe", "m2"]), 9, "an observe entry is"),
    ("state without params", [], _crafted(["params"], KeyError), 9, "missing key 'params'"),
    ("state with stop confidence 7", [], _crafted(["params", "stop", "confidence"], 7), 9, "confidence must be <= 1"),
    ("observe the initial modality again", ["start"], lambda m, c: json.dumps(
        {"op": "observe", "id": 1, "action": "m1", "counts": {"m1": c["m1"]}}), 1,
     "action 'm1' yields only modalities observed already"),
    ("observe the initial modality without counts", ["start"],
     '{"op": "observe", "id": 1, "action": "m1", "counts": {}}', 1, "yields only modalities observed already"),
    ("observe an action twice", ["start", "observe m2"], lambda m, c: json.dumps(
        {"op": "observe", "id": 1, "action": "m2", "counts": {"m2": c["m2"]}}), 1, "has been taken already"),
    ("observe counts beyond int64", ["start"], lambda m, c: json.dumps(
        {"op": "observe", "id": 1, "action": "m2", "counts": {"m2": [2**64] * 3}}), 1, "add up to more than"),
    ("a huge unknown key", [], json.dumps({"op": "posterior", "id": 1, "k" * 1_000_000: 1}), 1, "posterior: unknown keys"),
    ("a huge modality name", [], json.dumps({"op": "start", "id": 1, "observe": {"m" * 1_000_000: [-1]}}), 1,
     "negative count"),
    ("a huge action name", ["start"], json.dumps({"op": "observe", "id": 1, "action": "a" * 1_000_000, "counts": {}}), 1,
     "unknown action 'aaa"),
    ("observe an unknown session", [], '{"op": "observe", "id": 3, "action": "m2", "counts": {}}', 3, "unknown session id 3"),
    ("start an id in use", ["start"], lambda m, c: _start(c), 1, "already in use"),
]


def _line(x, model, c):
    return x(model, c) if callable(x) else x


@pytest.mark.parametrize("name, before, hostile, rid, message", CASES, ids=[x[0] for x in CASES])
def test_hostile_request_gets_one_clear_answer(model, c, name, before, hostile, rid, message):
    pre = {"start": _start(c), "observe m2": json.dumps({"op": "observe", "id": 1, "action": "m2",
                                                         "counts": {"m2": c["m2"]}})}
    lines = [pre[b] for b in before] + [_line(hostile, model, c), _start(c, rid="after"), '{"op": "posterior", "id": 1}']
    ans = _run(model, lines)
    assert len(ans) == len(lines)
    assert all(a["ok"] for a in ans[:len(before)])
    a = ans[len(before)]
    assert a["ok"] is False and a["id"] == rid, a
    assert message in a["error"] and not a["error"].startswith("internal error"), a["error"]
    assert len(json.dumps(a)) < 2000  # never an echo of a huge input
    assert ans[-2]["ok"], ans[-2]  # the server goes on
    assert ans[-1]["ok"] is bool(before), ans[-1]


# ------------------------------------------------------------------------------ line length

class _EndlessLine:
    """A stream holding one line of ``n`` characters without newline, then a request: fails a read without a bound."""

    def __init__(self, n, bound, after):
        self.left, self.bound, self.after = n, bound, after

    def readline(self, size=-1):
        assert 0 < size <= self.bound, f"readline({size}): not bounded by {self.bound}"
        if self.left > 0:
            k = min(size, self.left)
            self.left -= k
            return "x" * k
        line = self.after[:size]
        if "\n" in line:
            line = line[:line.index("\n") + 1]
        self.after = self.after[len(line):]
        return line


@pytest.mark.parametrize("n, max_line, ok", [
    (10**9, 1000, False),      # a 1 GB line without newline: read in 1,001-character chunks, answered, skipped
    (5000, 1000, False),
    (1001, 1000, False),
    (1000, 1000, None),        # exactly at the limit: read as a line (not JSON)
    (3, 1000, None),
])
def test_long_lines_are_read_in_bounded_chunks_and_skipped(model, c, n, max_line, ok):
    after = "\n" + '{"op": "posterior", "id": 1}\n'
    stream = _EndlessLine(n, max_line + 1, after)
    out = io.StringIO()
    serve(model, stream, out, settings=RecognitionSettings(n_samples=K), max_line=max_line)
    ans = [json.loads(a) for a in out.getvalue().splitlines()]
    assert len(ans) == 2 and ans[0]["ok"] is False
    if ok is False:
        assert f"longer than {max_line:,} characters" in ans[0]["error"]
    else:
        assert "not valid JSON" in ans[0]["error"]
    assert "unknown session id 1" in ans[1]["error"]  # the next line is read as the next request


# --------------------------------------------------------------------------------- limits

@pytest.mark.parametrize("kw, requests, message", [
    # a request may not ask for more than the larger of max_work and the server's own sessions (here 16 draws x
    # (4 chains x 100 burn-in + 200 samples) = 9,600 sweeps, which start on the defaults)
    ({"max_work": 1000}, [{"op": "start", "id": 1}, {"op": "start", "id": 2, "n_samples": 2000}],
     "start: one decision could take 38,400 Gibbs sweeps"),
    ({"max_work": 1000}, [{"op": "start", "id": 2, "n_samples": 2000}], "the limit is 9,600"),
    ({"max_work": 500, "mc": None}, [{"op": "start", "id": 1}, {"op": "start", "id": 2, "n_samples": 2000}],
     "2,400 Gibbs sweeps (1 model(s) x 1 draw(s)"),
    ({"max_work": 500, "mc": None}, [{"op": "start", "id": 2, "n_samples": 2000}], "the limit is 600"),
    ({"max_sessions": 2}, [{"op": "start", "id": i} for i in range(3)], "2 sessions are open"),
])
def test_server_limits(model, c, kw, requests, message):
    lines = [json.dumps({**r, "observe": {"m1": c["m1"]}}) for r in requests]
    ans = _run(model, lines, **kw)
    assert not ans[-1]["ok"] and message in ans[-1]["error"], ans[-1]
    assert all(a["ok"] for a in ans[:-1])


def test_a_session_ended_frees_its_place(model, c):
    lines = [_start(c, rid=1), '{"op": "end", "id": 1}', _start(c, rid=2)]
    assert [a["ok"] for a in _run(model, lines, max_sessions=1)] == [True, True, True]


def test_a_resumed_state_keeps_the_work_limit(model, c):
    doc = _state(model, c)
    doc["params"]["settings"]["burn_in"] = 400  # 16 x (4 x 400 + 200) = 28,800 sweeps
    line = json.dumps({"op": "start", "id": 9, "state": json.dumps(doc)})
    refused, = _run(model, [line], max_work=1000)
    assert not refused["ok"] and "28,800 Gibbs sweeps" in refused["error"] and "the limit is 9,600" in refused["error"]
    accepted, = _run(model, [line])
    assert accepted["ok"] and accepted["history"] == ["m2"]
