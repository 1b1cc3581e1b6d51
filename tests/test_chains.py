"""Several training chains (MHDP(n_chains, n_jobs)): reproducibility, the best-chain rule, the agreement
report and model files; and the growing table pool of the training state (a resumed chain is the same chain)."""

import json
import zipfile

import numpy as np
import pytest

from mhdp._gibbs import TrainState
from mhdp.data import Dataset
from mhdp.errors import InputError, ModelFileError
from mhdp.model import MHDP


def planted(n_per_class=6, n_classes=3, n_feat=30, seed=0):
    """Classes with disjoint bins in both modalities: every sensible chain finds the same partition."""
    rng = np.random.default_rng(seed)
    d = 4 * n_classes
    counts = {"a": np.zeros((n_per_class * n_classes, d), np.int64), "b": np.zeros((n_per_class * n_classes, d), np.int64)}
    labels = np.repeat(np.arange(n_classes), n_per_class)
    for j, c in enumerate(labels):
        for m in counts:
            p = np.zeros(d)
            p[4 * c : 4 * c + 4] = rng.dirichlet(np.ones(4) * 5)
            counts[m][j] = rng.multinomial(n_feat, p)
    return Dataset(modalities=("a", "b"), counts=counts, object_ids=None, labels=labels)


@pytest.fixture(scope="module")
def small():
    from mhdp.datasets import synthetic

    return synthetic(n_pure=4, n_mixed=2, random_state=3)


def _same_fit(a, b):
    assert np.array_equal(a.category_counts_, b.category_counts_)
    assert np.array_equal(a.category_posterior_, b.category_posterior_)
    assert np.array_equal(a.log_joint_, b.log_joint_)
    assert np.array_equal(a.chain_log_joint_, b.chain_log_joint_)
    assert np.array_equal(a.chain_score_, b.chain_score_)
    assert a.best_chain_ == b.best_chain_
    assert a.chain_ari_ == b.chain_ari_ or (np.isnan(a.chain_ari_) and np.isnan(b.chain_ari_))


def test_chains_reproducible_and_independent_of_n_jobs(small):
    fits = [MHDP(n_iter=15, random_state=11).fit(small, n_chains=3, n_jobs=nj) for nj in (1, 2, 3, None)]
    for f in fits[1:]:
        _same_fit(fits[0], f)
    again = MHDP(n_iter=15, random_state=11).fit(small, n_chains=3, n_jobs=2)
    _same_fit(fits[0], again)
    other = MHDP(n_iter=15, random_state=12).fit(small, n_chains=3, n_jobs=2)
    assert not np.array_equal(other.chain_log_joint_, fits[0].chain_log_joint_)


def test_chains_are_distinct_and_seeded_as_documented(small):
    """Chain c is the single chain of default_rng(SeedSequence([seed, c])); the model keeps the one with the best
    mean log joint over the last max(1, n_iter // 10) sweeps."""
    n_iter, seed, n_chains = 20, 5, 4
    m = MHDP(n_iter=n_iter, random_state=seed).fit(small, n_chains=n_chains)
    mods = small.modalities
    mats = [small.counts[k] for k in mods]
    w = np.ones(len(mods))
    a0 = np.full(len(mods), 2.0)
    finals, scores, counts = [], [], []
    for c in range(n_chains):
        rng = np.random.default_rng(np.random.SeedSequence([seed, c]))
        st = TrainState.from_counts(mats, w, a0, rng)
        trace = []
        for _ in range(n_iter):
            st.sweep(rng, 0.1, 1.0, split_merge=m.split_merge)
            trace.append(st.log_joint(0.1, 1.0))
        finals.append(trace[-1])
        scores.append(np.mean(trace[-2:]))
        counts.append(st.categories()[0])
    assert np.array_equal(m.chain_log_joint_, np.array(finals))
    assert np.array_equal(m.chain_score_, np.array(scores))
    assert len(set(finals)) == n_chains  # the chains differ
    best = int(np.argmax(scores))
    assert m.best_chain_ == best
    assert np.array_equal(m.category_counts_, counts[best])
    assert m.log_joint_[-1] == finals[best]
    assert m.n_chains_ == n_chains


def test_best_chain_rule_uses_the_tail_mean(small, monkeypatch):
    """A chain whose last value is highest but whose tail mean is lower is not kept."""
    m = MHDP(n_iter=30, random_state=2).fit(small, n_chains=3)
    assert m.best_chain_ == int(np.argmax(m.chain_score_))
    assert m.chain_score_[m.best_chain_] == pytest.approx(np.mean(m.log_joint_[-3:]), rel=0, abs=0)
    # the rule itself, on made-up traces: chain 1 ends highest, chain 0 has the best tail mean
    import mhdp.model as model_mod

    traces = {0: [-10.0] * 27 + [-5.0, -5.0, -6.0], 1: [-10.0] * 27 + [-50.0, -50.0, -4.0], 2: [-100.0] * 30}

    def fake_run_chains(self, seed, mats, wvec, avec, cfg, n_jobs):
        out = []
        for c in range(cfg.n_chains):
            st = TrainState.from_counts(mats, wvec, avec, np.random.default_rng(c))
            st.sweep(np.random.default_rng(c), cfg.lam, cfg.gamma)
            t = np.array(traces[c])
            out.append((st.categories(), cfg.lam, cfg.gamma, (t, np.full(30, cfg.lam), np.full(30, cfg.gamma)),
                        int(st.total_tables[0])))
        return out

    monkeypatch.setattr(model_mod.MHDP, "_run_chains", fake_run_chains)
    f = MHDP(n_iter=30, random_state=0).fit(small, n_chains=3)
    assert f.best_chain_ == 0
    assert np.array_equal(f.chain_log_joint_, [-6.0, -4.0, -100.0])
    assert np.array_equal(f.log_joint_, traces[0])


def test_chain_ari_range_and_agreement():
    ds = planted()
    easy = MHDP(n_iter=40, random_state=0, alpha0=0.5).fit(ds, n_chains=4)
    assert easy.chain_ari_ == 1.0
    from sklearn.metrics import adjusted_rand_score

    assert adjusted_rand_score(ds.labels, easy.training_argmax_) == 1.0
    from mhdp.datasets import synthetic

    hard = MHDP(n_iter=3, random_state=0, lam=5.0).fit(synthetic(n_pure=6, n_mixed=3, random_state=1), n_chains=3)
    assert -1.0 <= hard.chain_ari_ <= 1.0
    assert hard.chain_ari_ < 1.0  # three sweeps from different seeds do not agree on a hard problem
    single = MHDP(n_iter=3, random_state=0).fit(ds)
    assert single.n_chains_ == 1 and single.best_chain_ == 0 and np.isnan(single.chain_ari_)
    assert np.array_equal(single.chain_log_joint_, single.log_joint_[-1:])


def test_save_load_keeps_the_chain_report(small, tmp_path):
    m = MHDP(n_iter=10, random_state=4).fit(small, n_chains=3)
    p = m.save(tmp_path / "m.npz")
    r = MHDP.load(p)
    assert r.n_chains_ == 3 and r.best_chain_ == m.best_chain_ and r.chain_ari_ == m.chain_ari_
    assert np.array_equal(r.chain_log_joint_, m.chain_log_joint_)
    assert np.array_equal(r.chain_score_, m.chain_score_)
    one = MHDP(n_iter=10, random_state=4).fit(small)
    r1 = MHDP.load(one.save(tmp_path / "one.npz"))
    assert r1.n_chains_ == 1 and np.isnan(r1.chain_ari_)
    assert np.array_equal(r1.chain_log_joint_, one.chain_log_joint_)
    with zipfile.ZipFile(tmp_path / "one.npz") as zf:
        meta = json.loads(str(np.load(zf.open("meta.npy"))))
    assert meta["chains"] == {"n_chains": 1, "best": 0, "ari": None, "log_joint": [float(one.log_joint_[-1])],
                              "score": [float(one.chain_score_[0])]}  # one chain: written in full, ari null


@pytest.mark.parametrize("change", [dict(best="other"), dict(ari=1.5), dict(log_joint=[0.0]), dict(n_chains=1),
                                    dict(ari=None)])
def test_damaged_chain_report_refused(small, tmp_path, change):
    m = MHDP(n_iter=5, random_state=4).fit(small, n_chains=2)
    p = m.save(tmp_path / "m.npz")
    with zipfile.ZipFile(p) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    meta = json.loads(str(np.load(zipfile.ZipFile(p).open("meta.npy"))))
    ch = meta["chains"]
    for k, v in change.items():
        ch[k] = (1 - ch["best"]) if v == "other" else v
    import io

    buf = io.BytesIO()
    np.save(buf, np.array(json.dumps(meta)))
    members["meta.npy"] = buf.getvalue()
    bad = tmp_path / "bad.npz"
    with zipfile.ZipFile(bad, "w") as zf:
        for n, data in members.items():
            zf.writestr(n, data)
    with pytest.raises(ModelFileError, match="chains"):
        MHDP.load(bad)


@pytest.mark.parametrize("kw", [dict(n_chains=0), dict(n_chains=1.5), dict(n_jobs=0), dict(n_jobs=-2), dict(n_jobs="x")])
def test_bad_chain_parameters(small, kw):
    with pytest.raises(InputError):
        MHDP(n_iter=2).fit(small, **kw)


# ---------------------------------------------------------------- the table pool


class _RoomyState(TrainState):
    INITIAL_TABLES = 10**9  # every object gets as many slots as tokens: the pool never moves or grows


def test_growing_table_pool_is_the_same_chain(small):
    """Regions that move and a pool that grows (with the kernel stopped and resumed) give the chain of a state
    whose pool never changes, bit for bit."""
    mats = [small.counts[k] for k in small.modalities]
    w = np.ones(len(mats))
    a0 = np.full(len(mats), 2.0)
    tight = TrainState.from_counts(mats, w, a0, np.random.default_rng(0), kcap=256)
    roomy = _RoomyState.from_counts(mats, w, a0, np.random.default_rng(0), kcap=256)
    assert tight.table_n.shape[0] < roomy.table_n.shape[0]
    r1, r2 = np.random.default_rng(9), np.random.default_rng(9)
    calls = []
    for _ in range(6):
        calls.append(tight.sweep(r1, 3.0, 1.0))  # lam 3: ~15 tables per object, from regions of 4
        assert roomy.sweep(r2, 3.0, 1.0) == 1
        assert np.array_equal(tight.token_dish(), roomy.token_dish())
        assert np.array_equal(tight.tok_table, roomy.tok_table)
        assert tight.log_joint(3.0, 1.0) == roomy.log_joint(3.0, 1.0)
        assert tight.n_tables.sum() == tight.total_tables[0]
        # the slots past each object's tables are empty
        live = np.zeros(tight.table_n.shape[0], bool)
        for j in range(tight.n_tables.shape[0]):
            live[tight.tab_start[j] : tight.tab_start[j] + tight.n_tables[j]] = True
        assert np.all(tight.table_ntok[live] > 0) and np.all(tight.table_ntok[~live] == 0)
    assert calls[0] > 1  # the first sweep ran out of pool (kcap is large: no dish growth) and resumed
    for a, b in zip(tight.categories(), roomy.categories()):
        assert np.array_equal(a, b)


def test_narrow_token_dtypes():
    assert TrainState.bin_dtype(200) == np.uint8 and TrainState.bin_dtype(257) == np.uint16
    assert TrainState.bin_dtype(70_000) == np.int32
    assert TrainState.table_dtype(400) == np.int16 and TrainState.table_dtype(40_000) == np.int32
    # an object with more tokens than int16 holds, over more bins than uint8 holds
    n = 40_000
    counts = [np.full((1, 300), n // 300, np.int64)]
    st = TrainState.from_counts(counts, np.ones(1), np.ones(1), np.random.default_rng(0))
    assert st.tok_table.dtype == np.int32 and st.tok_bin.dtype == np.uint16
    st.sweep(np.random.default_rng(1), 5.0, 1.0)
    assert st.total_tables[0] == st.n_tables.sum() and st.n_tables[0] >= 1
    assert np.isclose(st.dish_bin[st.dish_list[: st.n_dishes[0]]].sum(), st.n_w.sum())
