"""mhdp.serve: the JSON-lines session server, driven through io.StringIO."""

import io
import json

import numpy as np
import pytest

import mhdp.session as session_mod  # noqa: E402

from mhdp.active import RecognitionSettings  # noqa: E402
from mhdp.serve import serve  # noqa: E402

K = 200


def _strict(text):
    def bad(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    return [json.loads(line, parse_constant=bad) for line in text.splitlines()]


def run(model, requests, **defaults):
    lines = [r if isinstance(r, str) else json.dumps(r) for r in requests]
    out = io.StringIO()
    n = serve(model, io.StringIO("\n".join(lines) + "\n"), out, **defaults)
    answers = _strict(out.getvalue())
    assert n == len(answers)
    return answers


def counts(ds, j, m):
    return ds.counts[m][j].tolist()


@pytest.fixture(scope="module")
def model(fitted_synthetic):
    return fitted_synthetic


def test_loop_agrees_with_a_session(model, synthetic_small):
    ds = synthetic_small
    reqs = [
        {"op": "start", "id": "a", "observe": {"m1": counts(ds, 3, "m1")}, "seed": 5, "n_samples": K},
        {"op": "suggest", "id": "a"},
        {"op": "observe", "id": "a", "action": "m2", "counts": {"m2": counts(ds, 3, "m2")}},
        {"op": "posterior", "id": "a"},
        {"op": "end", "id": "a"},
    ]
    ans = run(model, reqs)
    assert [a["ok"] for a in ans] == [True] * 5
    assert [a["op"] for a in ans] == ["start", "suggest", "observe", "posterior", "end"]
    assert all(a["id"] == "a" for a in ans)
    s = session_mod.Session(model, {"m1": ds.counts["m1"][3]}, settings=RecognitionSettings(n_samples=K), random_state=5)
    np.testing.assert_allclose(ans[0]["posterior"], s.posterior, rtol=0, atol=1e-15)
    assert ans[0]["category"] == s.category and ans[0]["history"] == [] and ans[0]["actions"]["m2"] == ["m2"]
    sug = s.suggest()
    assert ans[1]["action"] == sug.action and ans[1]["reason"] is None
    assert ans[1]["gain"] == pytest.approx(sug.gain, abs=1e-15)
    assert set(ans[1]["gains"]) == set(sug.gains)
    for a, g in sug.gains.items():
        assert ans[1]["gains"][a] == {"value": pytest.approx(g.value, abs=1e-15), "stderr": pytest.approx(g.stderr, abs=1e-15)}
    s.observe("m2", {"m2": ds.counts["m2"][3]})
    for a in ans[2:]:
        np.testing.assert_allclose(a["posterior"], s.posterior, rtol=0, atol=1e-15)
        assert a["history"] == ["m2"] and a["spent"] == pytest.approx(s.spent) and a["category"] == s.category
        assert "m2" not in a["remaining"] and len(a["remaining"]) == 18
    assert len(ans[3]["posterior"]) == model.n_categories_ + 1


def test_sessions_by_id_do_not_mix(model, synthetic_small):
    ds = synthetic_small
    start = lambda i, j: {"op": "start", "id": i, "observe": {"m1": counts(ds, j, "m1")}, "seed": 1}  # noqa: E731
    obs = lambda i, j: {"op": "observe", "id": i, "action": "m3", "counts": {"m3": counts(ds, j, "m3")}}  # noqa: E731
    post = lambda i: {"op": "posterior", "id": i}  # noqa: E731
    together = run(model, [start("x", 0), start(7, 40), obs(7, 40), obs("x", 0), post("x"), post(7)], settings=RecognitionSettings(n_samples=K))
    alone_x = run(model, [start("x", 0), obs("x", 0), post("x")], settings=RecognitionSettings(n_samples=K))
    alone_7 = run(model, [start(7, 40), obs(7, 40), post(7)], settings=RecognitionSettings(n_samples=K))
    assert together[4]["posterior"] == alone_x[2]["posterior"]
    assert together[5]["posterior"] == alone_7[2]["posterior"]
    assert together[5]["id"] == 7
    assert together[4]["posterior"] != together[5]["posterior"]


def test_every_error_class_answers_and_the_server_goes_on(model, synthetic_small):
    ds = synthetic_small
    good = {"op": "start", "id": "a", "observe": {"m1": counts(ds, 0, "m1")}}
    reqs = [
        "{not json",                                              # malformed line
        "[1, 2]",                                                 # not an object
        '{"op": "start", "id": "n", "observe": {"m1": [NaN, 1]}}',  # non-strict JSON
        {"op": "suggest"},                                        # no id
        {"op": "dance", "id": "a"},                               # unknown op
        {"op": ["start"], "id": "a"},                             # op not a string
        {"op": "suggest", "id": 1.5},                             # id neither string nor integer
        {"op": "suggest", "id": "nobody"},                        # unknown id
        good,
        good,                                                     # id in use
        {"op": "suggest", "id": "a", "extra": 1},                 # unknown key
        {"op": "observe", "id": "a", "action": "m2", "counts": {"m2": [1, 2]}},  # wrong number of bins
        {"op": "observe", "id": "a", "action": "m2", "counts": {"m2": [-1] + [1] * 9}},  # negative
        {"op": "observe", "id": "a", "action": "m2", "counts": {"m2": [1.5] * 10}},  # not integers
        {"op": "observe", "id": "a", "action": "m2", "counts": {"m2": "abc"}},  # not a list
        {"op": "observe", "id": "a", "action": "m2", "counts": [1, 2]},  # not a mapping
        {"op": "observe", "id": "a", "action": "m2", "counts": {"zz": [1] * 10}},  # unknown modality
        {"op": "observe", "id": "a", "action": "fly", "counts": {"m2": counts(ds, 0, "m2")}},  # unknown action
        {"op": "observe", "id": "a", "action": "m2"},             # no counts
        {"op": "start", "id": "b", "observe": {"m1": counts(ds, 0, "m1")}, "method": "psychic"},  # bad option
        {"op": "start", "id": "c", "observe": {"m1": counts(ds, 0, "m1")}, "costs": {"m2": "cheap"}},  # bad costs
        {"op": "posterior", "id": "a"},                           # still alive, nothing observed
        {"op": "end", "id": "a"},
        {"op": "posterior", "id": "a"},                           # ended
    ]
    ans = run(model, reqs, settings=RecognitionSettings(n_samples=K))
    assert len(ans) == len(reqs)
    oks = [a["ok"] for a in ans]
    ok_at = {8, 21, 22}
    assert oks == [i in ok_at for i in range(len(reqs))], [(i, a.get("error")) for i, a in enumerate(ans)]
    for i, a in enumerate(ans):
        if not a["ok"]:
            assert isinstance(a["error"], str) and a["error"], i
            assert not a["error"].startswith("internal error"), (i, a["error"])
    assert ans[0]["id"] is None and ans[3]["id"] is None
    assert ans[4]["op"] == "dance" and "unknown op" in ans[4]["error"]
    assert ans[5]["op"] is None and ans[6]["id"] is None
    assert ans[7]["id"] == "nobody" and "unknown session" in ans[7]["error"]
    assert "in use" in ans[9]["error"]
    assert ans[21]["history"] == [] and ans[22]["history"] == []


def test_stop_reason_and_nulls(model, synthetic_small):
    ds = synthetic_small
    obs = {m: counts(ds, 2, m) for m in ds.modalities}  # everything seen: nothing left to do
    ans = run(model, [{"op": "start", "id": 1, "observe": obs, "seed": 0}, {"op": "suggest", "id": 1}], settings=RecognitionSettings(n_samples=K))
    assert ans[1]["ok"] and ans[1]["action"] is None and ans[1]["reason"] == "no_actions"
    assert ans[1]["gain"] is None and ans[1]["stderr"] is None
    assert ans[0]["remaining"] == []


def test_save_and_resume(model, synthetic_small):
    ds = synthetic_small
    ans = run(model, [
        {"op": "start", "id": "a", "observe": {"m1": counts(ds, 5, "m1")}, "seed": 2},
        {"op": "observe", "id": "a", "action": "m4", "counts": {"m4": counts(ds, 5, "m4")}},
        {"op": "save", "id": "a"},
    ], settings=RecognitionSettings(n_samples=K))
    state = ans[2]["state"]
    assert isinstance(state, str)
    res = run(model, [{"op": "start", "id": "b", "state": state}, {"op": "posterior", "id": "b"},
                      {"op": "start", "id": "c", "state": "{}"}, {"op": "start", "id": "d", "state": state, "seed": 1}],
              settings=RecognitionSettings(n_samples=K))
    assert res[0]["ok"] and res[1]["posterior"] == ans[1]["posterior"] and res[1]["history"] == ["m4"]
    assert not res[2]["ok"] and not res[3]["ok"]


class _Flushes(io.StringIO):
    def __init__(self):
        super().__init__()
        self.flushed_at = []

    def flush(self):
        self.flushed_at.append(self.getvalue().count("\n"))
        super().flush()


def test_each_answer_flushed_in_order_and_blank_lines_skipped(model, synthetic_small):
    ds = synthetic_small
    inp = "\n".join([
        json.dumps({"op": "start", "id": "a", "observe": {"m1": counts(ds, 0, "m1")}}),
        "",
        "   ",
        json.dumps({"op": "posterior", "id": "a"}),
        "oops",
    ]) + "\n"
    out = _Flushes()
    n = serve(model, io.StringIO(inp), out, settings=RecognitionSettings(n_samples=K))
    assert n == 3
    assert out.flushed_at[:3] == [1, 2, 3]
    ans = _strict(out.getvalue())
    assert [a["ok"] for a in ans] == [True, True, False]


def test_label_target(model, synthetic_small):
    from mhdp.session import Session

    obs = {"m1": counts(synthetic_small, 4, "m1")}
    a = run(model, [{"op": "start", "id": 1, "observe": obs, "target": "labels", "n_samples": K},
                    {"op": "suggest", "id": 1},
                    {"op": "start", "id": 2, "observe": obs, "target": "label"}])
    s = Session(model, {"m1": np.array(obs["m1"])}, settings=RecognitionSettings(n_samples=K, target="labels"), random_state=0)
    want = s.label_posterior
    assert a[0]["ok"] and a[0]["label_posterior"] == pytest.approx({str(k): v for k, v in want.items()})
    assert a[1]["action"] == s.suggest().action
    assert not a[2]["ok"] and "target" in a[2]["error"]
    assert "label_posterior" not in run(model, [{"op": "start", "id": 1, "observe": obs, "n_samples": K}])[0]


def test_an_ensemble_behind_the_server(synthetic_small, tmp_path, capsys, monkeypatch):
    from mhdp.cli import main
    from mhdp.ensemble import fit_ensemble
    from mhdp.session import Session

    models = fit_ensemble(synthetic_small, 2, random_state=0, n_iter=20, split_merge=0)
    obs = {"m1": counts(synthetic_small, 7, "m1")}
    reqs = [{"op": "start", "id": "e", "observe": obs, "n_samples": K, "seed": 3}, {"op": "suggest", "id": "e"},
            {"op": "save", "id": "e"}]
    a = run(models, reqs)
    s = Session(models, {"m1": np.array(obs["m1"])}, settings=RecognitionSettings(n_samples=K), random_state=3)
    sug = s.suggest()
    assert a[1]["action"] == sug.action and a[1]["gain"] == pytest.approx(sug.gain)
    resumed = run(models, [{"op": "start", "id": "r", "state": a[2]["state"]}, {"op": "suggest", "id": "r"}])
    assert resumed[1]["action"] == sug.action
    # the command line: several model files are an ensemble
    files = [str(m.save(tmp_path / f"m{c}.npz")) for c, m in enumerate(models)]
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(json.dumps(r) for r in reqs[:2]) + "\n"))
    assert main(["serve", *files, "--samples", str(K)]) == 0
    out = _strict(capsys.readouterr().out)
    assert out[1]["action"] == sug.action and out[1]["gain"] == pytest.approx(sug.gain)
    from mhdp.datasets import synthetic
    from mhdp.model import MHDP

    other = MHDP(n_iter=5, split_merge=0, random_state=0).fit(synthetic(n_modalities=2, random_state=1))
    bad = other.save(tmp_path / "bad.npz")
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    assert main(["serve", files[0], str(bad)]) == 2  # not an ensemble: other modalities
    assert "modalities" in capsys.readouterr().err


def test_start_takes_a_stop_rule(model, synthetic_small):
    obs = {"m1": counts(synthetic_small, 3, "m1")}
    ans = run(model, [{"op": "start", "id": 1, "observe": obs, "n_samples": K, "stop": {"budget": 0}},
                      {"op": "suggest", "id": 1},
                      {"op": "start", "id": 2, "observe": obs, "n_samples": K, "stop": {"gain": 1e9, "time_budget": None}},
                      {"op": "suggest", "id": 2},
                      {"op": "start", "id": 3, "observe": obs, "stop": {"stop_gain": 0.1}},
                      {"op": "start", "id": 4, "observe": obs, "stop": {"budget": 1.5}}])
    assert ans[1]["action"] is None and ans[1]["reason"] == "budget"
    assert ans[3]["action"] is None and ans[3]["reason"] == "stop_gain"
    assert not ans[4]["ok"] and "unknown keys" in ans[4]["error"]
    assert not ans[5]["ok"] and "budget" in ans[5]["error"]
