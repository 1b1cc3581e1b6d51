"""Harness: candidate settings, category scores, active perception, IG calibration, peers.

Every fix is prototyped here, outside the library: a candidate is a preprocessing of the
Dataset (deterministic resampling or per-modality weights), hyperparameters chosen from the
data, and a number of chains; the fitted model comes with a ``transform`` applied to every
test observation before recognition (the same preprocessing as its training data).
"""
from __future__ import annotations

import dataclasses
import itertools
import time

import numpy as np

from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

from mhdp._balance import _dm_loglik, round_to_total
from mhdp.active import ModelPerception, RecognitionSettings, kl_divergence
from mhdp.data import PAPER_RESAMPLE, Dataset
from mhdp.labels import label_table
from mhdp.model import MHDP
from mhdp.representation import Representation


# ----------------------------------------------------------------------------- balancing
def largest_remainder(row, n):
    """Deterministic 'resampling' of one histogram to n features (the library's largest-remainder rounding)."""
    return np.asarray(row, dtype=np.int64).copy() if n is None else round_to_total(row, n)


def det_resample(counts, n):
    return np.stack([largest_remainder(r, n) for r in counts]) if n is not None else counts.copy()


def target_counts(train: Dataset, rule: str):
    """N^m from the data. 'capN': N where the mean features per object exceed N, else unchanged;
    'eqN': N for every modality (up or down: equal total per object); 'sqrt': ceil(sqrt(mean * d_m))
    capped by the mean; 'none': no change."""
    out = {}
    for m in train.modalities:
        tot = train.counts[m].sum(axis=1)
        mean = float(tot[tot > 0].mean())
        d = train.counts[m].shape[1]
        if rule == "none":
            out[m] = None
        elif rule.startswith("cap"):
            cap = int(rule[3:])
            out[m] = int(round(mean)) if mean > cap else None
            if out[m] is not None:
                out[m] = cap
        elif rule.startswith("eq"):
            out[m] = int(rule[2:])  # every modality to the same total, up or down
        elif rule == "sqrt":
            n = int(np.ceil(np.sqrt(mean * d)))
            out[m] = n if n < mean else None
        else:
            raise ValueError(f"unknown N^m rule {rule!r}")
    return out


# ----------------------------------------------------------------------------- candidates
@dataclasses.dataclass
class Candidate:
    """One setting to fit. balance: 'none' | 'resample' (random, the library's) | 'det' (largest
    remainder) | 'weight' (w^m = N^m / mean features); rule: N^m rule (see target_counts);
    alpha0: number | 'ml' (Dirichlet-multinomial marginal likelihood of an initial fit's
    categories); chains: fits with different seeds, the best log joint kept."""

    name: str
    balance: str = "none"
    rule: str = "none"
    lam: float = 0.1
    gamma: float = 1.0
    alpha0: object = 2.0
    hyper: bool = False
    chains: int = 1
    paper_authors: bool = False  # on the authors' data use PAPER_RESAMPLE instead of the rule
    defaults: bool = False  # MHDP() with no options at all (besides n_iter / random_state)
    recog_rule: str | None = None  # N^m rule for recognition / IG (det only): fit on `rule`, recognise on this one
    calibrate: bool | None = None  # RecognitionSettings(calibrate=...): effective feature counts from the overdispersion;
    # None: the library's default (True) for defaults=True, else False (the paper's estimator)
    target: str = "category"  # RecognitionSettings(target=...): IG about the category (the paper) or the label
    lib: dict = dataclasses.field(default_factory=dict)  # with defaults=True: MHDP(**lib) settings of the library
    label_smoothing: object = "loo"  # mhdp.labels.label_table(smoothing=...): for lacc, the label KL and target="labels"


@dataclasses.dataclass
class Fitted:
    cand: Candidate
    model: MHDP
    transform: object  # observation dict -> observation dict (deterministic)
    seconds: float
    chain_ari: float | None = None
    alpha0: dict | None = None
    log_joint: float = float("nan")


ALPHA_GRID = np.exp(np.linspace(np.log(0.01), np.log(20.0), 25))


def alpha0_ml(train: Dataset, assign, grid=ALPHA_GRID):
    """Per modality, the alpha0 of the grid maximising the marginal likelihood of the categories' pooled histograms
    (``assign``: each object's category, e.g. a first fit's training argmax). Measured in rounds 2-3 and not
    favoured by any benchmark, so the library dropped it (its ``MHDP(alpha0="ml")``); kept here for the records."""
    assign = np.asarray(assign)
    cats = np.unique(assign)
    out = {}
    for m in train.modalities:
        c = np.asarray(train.counts[m], dtype=np.float64)
        pooled = np.stack([c[assign == k].sum(axis=0) for k in cats])
        pooled = pooled[pooled.sum(axis=1) > 0]
        out[m] = (float(grid[len(grid) // 2]) if pooled.size == 0
                  else float(grid[int(np.argmax([_dm_loglik(pooled, float(a)) for a in grid]))]))
    return out


def fit_candidate(c: Candidate, train: Dataset, n_iter: int, seed: int, authors: bool = False) -> Fitted:
    t0 = time.perf_counter()
    if c.defaults:
        lib = dict(c.lib)
        temper = lib.pop("temper", None)
        model = MHDP(n_iter=n_iter, random_state=seed, **lib).fit(train)
        if temper is not None:
            model.temper(temper)
        return Fitted(c, model, lambda o: o, time.perf_counter() - t0, log_joint=float(model.log_joint_[-1]))
    nm = PAPER_RESAMPLE if (authors and c.paper_authors) else target_counts(train, c.rule)
    transform = lambda o: o  # noqa: E731
    # the paper's model (one categorical per modality) under every hand-made candidate, as before variables existed
    # and the library's balance rule of the time they were measured ("dispersion", the default until round 8)
    kw = dict(lam=c.lam, gamma=c.gamma, resample_hyper=c.hyper,
              representation=Representation(balance="dispersion", variables=None))
    data = train
    if c.balance == "resample":
        kw["representation"] = Representation(balance="dispersion", variables=None,
                                              resample={m: v for m, v in nm.items() if v is not None} or None)
    elif c.balance == "det":
        data = dataclasses.replace(train, counts={m: det_resample(train.counts[m], nm[m]) for m in train.modalities})
        transform = lambda o: {m: largest_remainder(v, nm[m]) for m, v in o.items()}  # noqa: E731
    elif c.balance == "weight":
        means = {m: float(train.counts[m].sum(1)[train.counts[m].sum(1) > 0].mean()) for m in train.modalities}
        kw["weights"] = {m: (nm[m] / means[m] if nm[m] is not None else 1.0) for m in train.modalities}
    elif c.balance != "none":
        raise ValueError(c.balance)
    alpha0 = c.alpha0
    if alpha0 == "ml":
        init = MHDP(n_iter=max(10, n_iter // 2), alpha0=2.0, random_state=seed, **kw).fit(data)
        alpha0 = alpha0_ml(data, init.training_argmax_)
    models = []
    for ch in range(c.chains):
        models.append(MHDP(n_iter=n_iter, alpha0=alpha0, random_state=seed + 1000 * ch, **kw).fit(data))
    lj = [float(np.mean(m.log_joint_[-max(1, n_iter // 10):])) for m in models]
    best = models[int(np.argmax(lj))]
    chain_ari = None
    if len(models) > 1:
        chain_ari = float(np.mean([adjusted_rand_score(a.training_argmax_, b.training_argmax_)
                                   for a, b in itertools.combinations(models, 2)]))
    if c.recog_rule is not None and c.balance == "det":
        # recognise from histograms balanced by another rule (e.g. fit with equal totals, recognise without
        # inflating small modalities); the IG's virtual observation counts (n_features = the median of
        # training_counts_) follow the same rule
        nr = target_counts(train, c.recog_rule)
        transform = lambda o: {m: largest_remainder(v, nr[m]) for m, v in o.items()}  # noqa: E731
        best.training_counts_ = {m: det_resample(train.counts[m], nr[m]) for m in train.modalities}
    return Fitted(c, best, transform, time.perf_counter() - t0, chain_ari,
                  alpha0 if isinstance(alpha0, dict) else None, max(lj))


def category_scores(model, labels):
    z = model.training_argmax_
    return {"ari": float(adjusted_rand_score(labels, z)), "nmi": float(normalized_mutual_info_score(labels, z)),
            "C": int(model.n_categories_)}


def label_to_category(model, labels):
    """Each label -> the category holding most training objects of that label."""
    z = model.training_argmax_
    return {int(l): int(np.bincount(z[labels == l]).argmax()) for l in np.unique(labels)}


# ----------------------------------------------------------------------------- clustering references
def reference_clusterings(train: Dataset, seeds=(0, 1, 2)):
    """How separable the classes are without labels: k-means and spectral clustering told the true number of
    classes, on the views' standardised square-root proportions concatenated (mean ARI / NMI over seeds)."""
    from sklearn.cluster import KMeans, SpectralClustering
    from sklearn.preprocessing import StandardScaler

    lab = train.labels
    k = len(np.unique(lab))
    props = []
    for m in train.modalities:
        c = train.counts[m].astype(np.float64)
        tot = c.sum(axis=1, keepdims=True)
        props.append(np.sqrt(c / np.where(tot > 0, tot, 1.0)))
    x = StandardScaler().fit_transform(np.hstack(props))
    out = {}
    for name, make in (("k-means, true k", lambda s: KMeans(k, n_init=10, random_state=s)),
                       ("spectral, true k", lambda s: SpectralClustering(k, random_state=s, affinity="nearest_neighbors",
                                                                         n_neighbors=10))):
        t0 = time.perf_counter()
        z = [make(s).fit_predict(x) for s in seeds]
        out[name] = {"ari": float(np.mean([adjusted_rand_score(lab, zi) for zi in z])),
                     "nmi": float(np.mean([normalized_mutual_info_score(lab, zi) for zi in z])), "C": k,
                     "seconds": (time.perf_counter() - t0) / len(seeds)}
    return out


# ----------------------------------------------------------------------------- tomotopy
def tomotopy_scores(train: Dataset, seed: int, balance_n=None, initial_k=20, alpha=0.1, eta=0.01, gamma=1.0,
                    iters=500):
    """tomotopy HDPModel on the concatenated vocabulary; category = argmax topic of each document."""
    import tomotopy as tp

    t0 = time.perf_counter()
    mdl = tp.HDPModel(initial_k=initial_k, alpha=alpha, eta=eta, gamma=gamma, seed=seed)
    for j in range(train.n_objects):
        words = []
        for m in train.modalities:
            row = train.counts[m][j]
            if balance_n is not None and balance_n.get(m) is not None:
                row = largest_remainder(row, balance_n[m])
            for b in np.flatnonzero(row):
                words.extend([f"{m}:{b}"] * int(row[b]))
        mdl.add_doc(words)
    mdl.optim_interval = 0
    mdl.train(iters, workers=1)
    z = np.array([int(np.argmax(d.get_topic_dist())) for d in mdl.docs])
    lab = train.labels
    return {"ari": float(adjusted_rand_score(lab, z)), "nmi": float(normalized_mutual_info_score(lab, z)),
            "C": int(len(np.unique(z))), "seconds": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- active perception
def active_perception(fitted: Fitted, train_labels, test: Dataset, first: str, n_objects: int, n_samples: int, seed: int,
                      per_object: bool = False):
    """Greedy IG vs random vs per-object oracle, after one and two actions (one action per modality).

    Accuracy (acc): argmax of the posterior == the category of the object's label (label_to_category).
    Label accuracy (lacc): the most probable label P(l | X) = sum_k P(k | X) P(l | k) (mhdp.labels.label_table)
    == the object's label; it does not punish a label spread over several categories.
    KL: KL(full-information posterior || posterior after the actions). Oracle: per object, the
    best action (set) for each score separately (any correct one for accuracy, least KL for KL). Calibration per modality:
    predicted IG of the first action vs realised KL(after || before) of the category posterior (and of the label
    posterior: what target="labels" predicts), top probability vs accuracy. With ``per_object``, ``res["objects"]``
    holds per test object and candidate view the predicted IG, the KL to the full posterior and the label accuracy
    after the first view and that one, and what is known before acting (the label posterior and the entropy of the
    category posterior after the first view): see bench_policy_bound.py.
    """
    model = fitted.model
    cal = fitted.cand.defaults if fitted.cand.calibrate is None else fitted.cand.calibrate
    ap = ModelPerception(model, settings=RecognitionSettings(n_samples=n_samples, calibrate=cal, target=fitted.cand.target), random_state=seed)
    table = label_table(model, np.asarray(train_labels), smoothing=fitted.cand.label_smoothing)
    if ap.label_table is not None:  # target="labels": the objective's table is the one scored
        ap.label_table = table
    rng = np.random.default_rng(seed)
    lab2cat = label_to_category(model, train_labels)
    cands = [m for m in model.modalities_ if m != first]
    idx = np.arange(test.n_objects)
    if n_objects < idx.size:  # the same objects for every candidate: fixed stride over the sorted test set
        idx = idx[np.linspace(0, idx.size - 1, n_objects).round().astype(int)]
    obs = [ap.prepare(fitted.transform(test.observation(int(j))), rng) for j in idx]
    truth = np.array([lab2cat.get(int(test.labels[j]), -1) for j in idx])
    sets = [(first,)] + [(first, a) for a in cands] + [tuple(sorted((first,) + p)) for p in itertools.combinations(cands, 2)]
    sets.append(tuple(model.modalities_))
    sets = list(dict.fromkeys(sets))
    recs = {}
    for s in sets:
        rs = ap.recognize_many([{m: o[m] for m in s} for o in obs], random_state=rng, prepared=True)
        recs[s] = rs
    full = recs[tuple(model.modalities_)]
    n = len(idx)
    key1 = {a: (first, a) for a in cands}
    key2 = {p: tuple(sorted((first,) + p)) for p in itertools.combinations(cands, 2)}

    def acc(s, i):
        return float(recs[s][i].argmax == truth[i])

    def kl(s, i):
        return kl_divergence(full[i].posterior, recs[s][i].posterior)

    def lacc(s, i):
        return float(table.predict(recs[s][i]) == test.labels[idx[i]])

    scores = {"acc": acc, "lacc": lacc}
    out = {k: [] for k in ("kl0", "g_kl1", "r_kl1", "o_kl1", "g_kl2", "r_kl2", "o_kl2")}
    for sc in scores:
        out.update({k.replace("acc", sc): [] for k in ("acc0", "g_acc1", "r_acc1", "o_acc1", "g_acc2", "r_acc2",
                                                      "o_acc2", "acc_full")})
    cal = {a: {"pred": [], "real": [], "real_label": [], "top": [], "acc": [], "lacc": []} for a in cands}
    chosen = []
    for i in range(n):
        r0 = recs[(first,)][i]
        for sc, f in scores.items():
            out[f"{sc}0"].append(f((first,), i))
            out[f"{sc}_full"].append(f(tuple(model.modalities_), i))
        out["kl0"].append(kl((first,), i))
        ig = {a: ap.set_gain(r0, [a], random_state=rng).value for a in cands}
        for a in cands:
            r1 = recs[key1[a]][i]
            cal[a]["pred"].append(ig[a])
            cal[a]["real"].append(kl_divergence(r1.posterior, r0.posterior))
            cal[a]["real_label"].append(kl_divergence(table.posterior(r1), table.posterior(r0)))
            cal[a]["top"].append(float(r1.posterior.max()))
            cal[a]["acc"].append(acc(key1[a], i))
            cal[a]["lacc"].append(lacc(key1[a], i))
        g1 = max(cands, key=lambda a: ig[a])
        chosen.append(g1)
        for sc, f in scores.items():
            out[f"g_{sc}1"].append(f(key1[g1], i))
            out[f"r_{sc}1"].append(np.mean([f(key1[a], i) for a in cands]))
            out[f"o_{sc}1"].append(max(f(key1[a], i) for a in cands))
        out["g_kl1"].append(kl(key1[g1], i))
        out["r_kl1"].append(np.mean([kl(key1[a], i) for a in cands]))
        o1 = min(cands, key=lambda a: kl(key1[a], i))
        out["o_kl1"].append(kl(key1[o1], i))
        if len(cands) >= 2:
            r1 = recs[key1[g1]][i]
            rest = [a for a in cands if a != g1]
            ig2 = {a: ap.set_gain(r1, [a], random_state=rng).value for a in rest}
            g2 = max(rest, key=lambda a: ig2[a])
            pk = lambda a, b: key2[tuple(x for x in cands if x in (a, b))]  # noqa: E731
            for sc, f in scores.items():
                out[f"g_{sc}2"].append(f(pk(g1, g2), i))
                out[f"r_{sc}2"].append(np.mean([f(s, i) for s in key2.values()]))
                out[f"o_{sc}2"].append(max(f(s, i) for s in key2.values()))
            out["g_kl2"].append(kl(pk(g1, g2), i))
            out["r_kl2"].append(np.mean([kl(s, i) for s in key2.values()]))
            o2 = min(key2.values(), key=lambda s: kl(s, i))
            out["o_kl2"].append(kl(o2, i))
    res = {k: float(np.mean(v)) if v else float("nan") for k, v in out.items()}
    res["n"] = n
    for sc in ("acc", "lacc", "kl"):  # paired standard error of greedy - random after one action
        d = np.asarray(out[f"g_{sc}1"]) - np.asarray(out[f"r_{sc}1"])
        res[f"se_diff_{sc}1"] = float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    for sc in ("acc", "lacc"):  # the best single view in hindsight (the same view for every object)
        res[f"b_{sc}1"] = float(max(np.mean(cal[a][sc]) for a in cands))
    res["greedy_choice"] = {a: chosen.count(a) / n for a in cands}
    if per_object:
        def entropy(p):
            p = np.asarray(p)
            return float(-(p[p > 0] * np.log(p[p > 0])).sum())

        res["objects"] = {
            "views": cands,
            "pred": np.array([cal[a]["pred"] for a in cands]).T,
            "kl": np.array([[kl(key1[a], i) for a in cands] for i in range(n)]),
            "lacc": np.array([cal[a]["lacc"] for a in cands]).T,
            "label_post0": np.array([table.posterior(recs[(first,)][i]) for i in range(n)]),
            "entropy0": np.array([entropy(recs[(first,)][i].posterior) for i in range(n)]),
        }
    res["calibration"] = {
        a: {"pred": float(np.mean(v["pred"])), "real": float(np.mean(v["real"])),
            "ratio": float(np.mean(v["real"]) / max(np.mean(v["pred"]), 1e-12)),
            "real_label": float(np.mean(v["real_label"])),
            # against what the objective predicts: the category's KL, or the label posterior's for target="labels"
            "ratio_target": float(np.mean(v["real_label" if fitted.cand.target == "labels" else "real"])
                                  / max(np.mean(v["pred"]), 1e-12)),
            "top": float(np.mean(v["top"])), "acc": float(np.mean(v["acc"])), "lacc": float(np.mean(v["lacc"]))}
        for a, v in cal.items()}
    return res


def first_action_agreement(cand: Candidate, bench, seeds, n_iter, n_samples, fixed_fit=False):
    """Authors' data, vision first: the greedy first action of each test object for each seed (fit + decision;
    with ``fixed_fit`` one model fitted with seed 0 and only the decision's seed varies)."""
    choices = []
    f0 = fit_candidate(cand, bench.train, n_iter, 0, authors=True) if fixed_fit else None
    for s in seeds:
        f = f0 if fixed_fit else fit_candidate(cand, bench.train, n_iter, s, authors=True)
        ap = ModelPerception(f.model, settings=RecognitionSettings(n_samples=n_samples), random_state=s)
        rng = np.random.default_rng(s)
        cands = [m for m in f.model.modalities_ if m != bench.first]
        row = []
        obs = [ap.prepare(f.transform(bench.test.observation(j)), rng) for j in range(bench.test.n_objects)]
        recs = ap.recognize_many([{bench.first: o[bench.first]} for o in obs], random_state=rng, prepared=True)
        for r in recs:
            ig = {a: ap.set_gain(r, [a], random_state=rng).value for a in cands}
            row.append(max(cands, key=lambda a: ig[a]))
        choices.append(row)
    ch = np.array(choices)
    same = np.all(ch == ch[0], axis=0)
    pairs = float(np.mean([np.mean(ch[i] == ch[j]) for i, j in itertools.combinations(range(len(seeds)), 2)]))
    return {"all_same": float(same.mean()), "pairwise": pairs, "choices": ch.T.tolist()}
