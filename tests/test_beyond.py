"""Beyond the paper: costs and time budgets, stopping rules, actions with several modalities, adaptive Monte Carlo."""

import json

import numpy as np
import pytest

from mhdp.active import ActivePerception, AdaptiveMC, AdaptiveObjective, compare_adaptive_mc, evaluate
from mhdp.cli import main
from mhdp.errors import InputError


@pytest.fixture(scope="module")
def exp1_test(real_data_dir):
    from mhdp.data import load_dataset

    return load_dataset(real_data_dir, split="test")


def test_time_budget_is_never_exceeded(fitted_real, exp1_test):
    costs = {"as": 30.0, "ah": 30.0, "h": 40.0}
    r = evaluate(fitted_real, exp1_test, ["v"], ["greedy", "lazy", "random"], n_samples=400, costs=costs, time_budget=60.0,
                 objects=range(0, 17, 2), random_state=0)
    for m in ("greedy", "lazy", "random"):
        for seq in r[m]["sequences"]:
            assert sum(costs[a] for a in seq) <= 60.0
        assert r[m]["time"][-1] <= 60.0
        vt = r[m]["vs_time"]
        assert vt["time"][0] == 0.0 and len(vt["kl"]) == len(vt["time"])


def test_costs_reorder_by_gain_per_second(fitted_real, exp1_test):
    """An action made very expensive is chosen last by cost-benefit greedy."""
    costs = {"as": 1.0, "ah": 1000.0, "h": 1.0}
    r = evaluate(fitted_real, exp1_test, ["v"], ["greedy"], n_samples=400, costs=costs, objects=range(0, 17, 4), random_state=0)
    for seq in r["greedy"]["sequences"]:
        assert seq[-1] == "ah"


def test_stopping_rules(fitted_real, exp1_test):
    r = evaluate(fitted_real, exp1_test, ["v"], ["greedy"], n_samples=400, objects=range(0, 17, 2), random_state=0)
    st = r["greedy"]["stopping"]
    saved = [st["gain_below"][k]["actions_saved"] for k in sorted(st["gain_below"], key=float)]
    assert saved == sorted(saved)  # a higher threshold stops earlier
    assert st["run_to_end"]["actions_saved"] == 0.0
    conf = [st["confidence_above"][k]["actions_saved"] for k in sorted(st["confidence_above"], key=float)]
    assert conf == sorted(conf, reverse=True)  # a stricter confidence stops later
    # the rule applied for real: every run stops before the end
    r2 = evaluate(fitted_real, exp1_test, ["v"], ["greedy"], n_samples=400, objects=[0, 4], stop_gain_below=100.0, random_state=0)
    assert all(len(s) == 0 for s in r2["greedy"]["sequences"])


def test_joint_ig_beats_separate_modalities_on_bundled_actions():
    """Where an action's two modalities are redundant, adding their single IGs overrates it.

    Joint IG is never worse after the first action, and better on average over
    seeds (on a seed where the model merges the classes of a group, both rules
    agree: the redundant pair is then the informative action).
    """
    from mhdp.datasets import bundled_actions
    from mhdp.model import MHDP

    kl1 = {"joint": [], "sum": []}
    tap_first = []
    for seed in range(3):
        ds = bundled_actions(random_state=seed)
        m = MHDP(n_iter=200, random_state=seed).fit(ds)
        for rule in kl1:
            r = evaluate(m, ds, ["start"], ["greedy"], actions=ds.actions, n_samples=1000, combine=rule, random_state=seed)
            kl1[rule].append(r["greedy"]["kl"][1])
            if rule == "sum":
                tap_first.append(np.mean([s[0] == "tap" for s in r["greedy"]["sequences"]]))
    assert np.mean(tap_first) > 0.8  # summed, the redundant pair looks twice as good
    for j, s in zip(kl1["joint"], kl1["sum"]):
        assert j <= s + 0.02
    assert np.mean(kl1["joint"]) < 0.7 * np.mean(kl1["sum"])
    with pytest.raises(InputError, match="combine"):
        AdaptiveObjective(ActivePerception(m, n_samples=10), {"start": ds.counts["start"][0]}, {}, combine="magic")


def test_adaptive_mc_agrees_and_uses_fewer_samples(fitted_real, exp1_test):
    r = compare_adaptive_mc(fitted_real, exp1_test, ["v"], methods=("lazy",), mc=AdaptiveMC(target_se=0.02, k_min=250),
                            n_samples=2000, objects=range(0, 17, 3), random_state=0)
    e = r["lazy"]
    assert e["decisions"] == 12
    assert e["share_same_as_fixed"] >= 0.75
    assert e["mean_samples_per_evaluation"] < 2000


def test_adaptive_mc_reaches_the_target_or_uses_everything(fitted_real, exp1_test):
    ap = ActivePerception(fitted_real, n_samples=2000, random_state=0)
    rec = ap.recognize(ap.prepare(exp1_test.observation(14, ["v"]), 0), prepared=True)
    est = ap.adaptive_gain(rec, ["h"], AdaptiveMC(target_se=0.05, k_min=200))
    assert est.stderr <= 0.05 or est.n_samples == 2000
    settled = ap.adaptive_gain(rec, ["h"], AdaptiveMC(target_se=1e-9, k_min=200), threshold=est.value + 10.0)
    assert settled.n_samples < 2000  # far from the threshold: settled at once


def test_cli_costs_actions_and_stopping(tmp_path, real_data_dir, capsys):
    model = tmp_path / "m.npz"
    assert main(["fit", str(real_data_dir), "-o", str(model), "--iterations", "60", "--seed", "3", "--resample", "paper", "-q"]) == 0
    files = sorted(str(p) for p in (real_data_dir / "test").glob("object12_*.csv"))
    assert main(["plan", str(model), *files, "--observed", "v", "--costs", "as=30,ah=30,h=40", "--time-budget", "60",
                 "--samples", "400", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["cost_spent"] <= 60
    assert main(["plan", str(model), *files, "--observed", "v", "--actions", "shake=as+h;hit=ah", "--samples", "400", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["information_gain"]) == {"shake", "hit"}
    assert main(["plan", str(model), *files, "--observed", "v", "--costs", "zz=3"]) == 2
    assert "unknown action" in capsys.readouterr().err
    out = tmp_path / "ev.json"
    assert main(["evaluate", str(model), str(real_data_dir / "test"), "--initial", "v", "--methods", "greedy", "--samples", "200",
                 "--costs", "as=30,ah=30,h=40", "--adaptive-mc", "0.05", "--json", str(out), "-q"]) == 0
    res = json.loads(out.read_text())
    assert "vs_time" in res["greedy"] and "stopping" in res["greedy"]
    assert "stopping rules replayed" in capsys.readouterr().out


def test_actions_from_modalities_toml_reach_the_planner(tmp_path, capsys):
    from mhdp.datasets import bundled_actions
    from mhdp.model import MHDP

    ds = bundled_actions(objects_per_class=4, random_state=0)
    d = tmp_path / "data"
    d.mkdir()
    for m in ds.modalities:
        np.savetxt(d / f"{m}.csv", ds.counts[m], fmt="%d", delimiter=",")
    (d / "modalities.toml").write_text('[actions]\ntap = ["coarse1", "coarse2"]\nsqueeze = ["fine", "noise1"]\nwave = ["noise2", "noise3"]\n')
    model = tmp_path / "m.npz"
    assert main(["fit", str(d), "-o", str(model), "--iterations", "30", "--seed", "0", "-q"]) == 0
    assert MHDP.load(model).actions_ == {"tap": ["coarse1", "coarse2"], "squeeze": ["fine", "noise1"], "wave": ["noise2", "noise3"]}
    obj = tmp_path / "obj"
    obj.mkdir()
    np.savetxt(obj / "start.csv", ds.counts["start"][:1], fmt="%d", delimiter=",")
    assert main(["plan", str(model), str(obj), "--observed", "start", "--samples", "200", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["information_gain"]) == {"tap", "squeeze", "wave"}
