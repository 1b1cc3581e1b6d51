"""The reproductions at a reduced size: files, JSON interface, and the paper's qualitative claims."""

import json

import pytest

from mhdp.errors import InputError
from mhdp.experiments import bundled, demo, exp1, exp2


@pytest.fixture(scope="module")
def exp1_small(tmp_path_factory, real_data_dir):
    out = tmp_path_factory.mktemp("exp1")
    return out, exp1(real_data_dir, out, seeds=2, n_samples=1000, n_iter=150, sd_repeats=10, sd_ks=(100, 2000), progress=False)


@pytest.mark.slow
def test_exp1_outputs(exp1_small):
    out, res = exp1_small
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["recognized"]) == {"v_only", "v_ig_min", "v_ig_mid", "v_ig_max", "full"}
    for v in doc["recognized"].values():
        assert set(v) == {"mean", "sd"} and 0 <= v["mean"] <= 17
    assert set(doc["kl_curves"]) >= {"greedy", "lazy", "best", "worst", "average"}
    assert doc["n_categories"] >= 5
    for f in doc["figures"].values():
        assert (out / f).stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "| paper | 8 | 11 | 15 | 16 | 17 |" in report


@pytest.mark.slow
def test_exp1_qualitative_claims(exp1_small):
    _, res = exp1_small
    kl = res["mean_kl_after"]
    assert kl["v_ig_max"]["mean"] < kl["v_only"]["mean"] and kl["v_ig_mid"]["mean"] < kl["v_only"]["mean"]
    assert kl["v_ig_max"]["mean"] < kl["v_ig_min"]["mean"]
    r = res["recognized"]
    assert r["v_ig_max"]["mean"] >= r["v_ig_min"]["mean"] and r["full"]["mean"] >= 16
    area = {m: sum(v) for m, v in res["kl_curves"].items()}
    assert area["greedy"] < area["random"] and area["lazy"] < area["random"]
    assert res["ig_evaluations"]["lazy"]["mean"] < res["ig_evaluations"]["greedy"]["mean"]
    sd = res["ig_sd_vs_k"]["sd"]  # the Monte Carlo error falls with K
    for a in sd:
        assert sd[a][-1] < sd[a][0]


@pytest.mark.slow
def test_exp2_small(tmp_path):
    res = exp2(tmp_path, seeds=1, n_samples=400, n_iter=150, progress=False, objects=list(range(0, 63, 5)))
    doc = json.loads((tmp_path / "results.json").read_text())
    assert set(doc["kl_curves"]) == {"greedy", "lazy", "random"}
    assert len(doc["kl_curves"]["greedy"]) == 20
    assert doc["ari_pure"]["mean"] >= 0.85
    area = res["kl_area"]
    assert area["greedy"] < area["random"] and area["lazy"] < area["random"]
    ev = res["ig_evaluations"]
    assert ev["greedy"]["mean"] == 190 and ev["lazy"]["mean"] < 0.7 * 190
    assert "fig15" in res["figures"]  # object 51 is among the evaluated objects
    assert set(doc["figures"]) == {"fig13", "fig14", "fig15"}


@pytest.mark.slow
def test_bundled_and_demo_write_their_files(tmp_path):
    res = bundled(tmp_path / "b", seeds=1, n_samples=200, n_iter=40, progress=False)
    assert (tmp_path / "b" / "report.md").read_text() == res["report"]
    assert set(res["kl_curves"]) == {"joint", "sum", "max"}


@pytest.mark.parametrize("kwargs, needle", [(dict(seeds=0), "seeds"), (dict(sd_repeats=1), "sd_repeats")])
def test_exp1_refuses_bad_settings_before_running(tmp_path, kwargs, needle):
    with pytest.raises(InputError, match=needle):
        exp1(tmp_path / "nodata", tmp_path / "out", progress=False, **kwargs)


def test_output_folder_that_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="not a directory"):
        demo(out=f, quick=True, progress=False)
