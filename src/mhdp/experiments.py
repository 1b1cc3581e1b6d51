"""Reproductions of the paper's experiments (``mhdp reproduce exp1|exp2``) and ``mhdp demo``.

Each run writes ``results.json`` (the JSON keys named in the issues are an
interface: ``recognized``, ``kl_curves``, ``ig_evaluations``,
``n_categories``), PNG figures and ``report.md`` with the paper's numbers
beside ours.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import plots
from ._validation import check_int
from .active import ModelPerception, RecognitionSettings, kl_divergence
from .errors import InputError
from .protocol import evaluate
from .util import atomic_write_text, prepare_output_dir

__all__ = ["exp1", "exp2", "bundled", "demo", "PAPER_EXP1", "PAPER_EXP2"]

#: The paper's reported numbers (Table 1 and section 6).
PAPER_EXP1 = {
    "recognized": {"v_only": 8, "v_ig_min": 11, "v_ig_mid": 15, "v_ig_max": 16, "full": 17},
    "n_objects": 17,
    "ig_seconds": "< 1",
    "k_needed": 1000,
}
PAPER_EXP2 = {
    "n_categories": 14,
    "ig_evaluations": {"lazy": {"mean": 71.7, "sd": 5.2}, "greedy": {"mean": 190.0, "sd": 0.0}},
}

_KEYS = ("v_only", "v_ig_min", "v_ig_mid", "v_ig_max", "full")


def paper(n_samples: int) -> dict:
    """The paper's perception, as :func:`mhdp.protocol.evaluate` keywords: its estimator
    (:meth:`RecognitionSettings.paper <mhdp.active.RecognitionSettings.paper>`, no calibration) at K =
    ``n_samples``, and one estimate per decision (``mc=None``: no extra draws for near-ties, no tie rule)."""
    return {"settings": RecognitionSettings.paper(n_samples=n_samples), "mc": None}


def _say(log, msg):
    """Report progress through the caller's ``log`` callable (the CLI prints it); silent without one."""
    if log is not None:
        log(msg)


def _mean_sd(xs):
    xs = np.asarray(xs, dtype=float)
    return {"mean": float(xs.mean()), "sd": float(xs.std(ddof=1)) if xs.size > 1 else 0.0}


def _bar(total, desc, progress):
    from ._progress import tqdm

    return tqdm(total=total, desc=desc, leave=False, disable=None if progress else True)


# ---------------------------------------------------------------------------
# Experiment 1
# ---------------------------------------------------------------------------


def exp1(data_dir, out, seeds: int = 5, n_samples: int = 5000, n_iter: int = 200, sd_repeats: int = 100,
         sd_ks=(10, 100, 1000, 5000), progress: bool = True, random_state: int = 0, figures: bool = True,
         log=None, workers: int | None = 1, backend: str = "processes", ray_address: str | None = None,
         threads: int | None = None) -> dict:
    """Section 5: the real robot data of 17 objects, vision first.

    Trains on ``training/`` (all four modalities, resampled to the paper's
    N^m, w^m = 1), then for each of the 17 test objects starts from vision
    only. Repeated for ``seeds`` model seeds; figures use the first.
    ``results.json`` and ``report.md`` are written before the figures.
    ``log`` (a callable taking a string) receives progress messages.
    ``workers``, ``backend``, ``ray_address`` and ``threads`` run the
    protocol's objects in parallel (see :func:`mhdp.protocol.evaluate`; the
    results do not depend on them).
    """
    from .data import PAPER_RESAMPLE, load_dataset

    seeds = check_int("seeds", seeds, minimum=1)
    sd_repeats = check_int("sd_repeats", sd_repeats, minimum=2)
    out = prepare_output_dir(out)
    train = load_dataset(data_dir, split="training")
    test = load_dataset(data_dir, split="test")
    if train.modalities != ("v", "as", "ah", "h") or sorted(test.object_ids) != sorted(train.object_ids):
        raise InputError(f"{data_dir}: expected the authors' layout (modalities v, as, ah, h; test twins of the training objects)")
    per_seed = []
    first = None
    t_ig = []
    for s in range(seeds):
        seed = random_state + s
        rec, details = _exp1_seed(train, test, seed, n_samples, n_iter, PAPER_RESAMPLE, progress, log, t_ig,
                                  dict(workers=workers, backend=backend, ray_address=ray_address, threads=threads))
        per_seed.append(rec)
        if first is None:
            first = details
    sd_vs_k = _exp1_sd_vs_k(first["model"], test, sd_ks, sd_repeats, random_state, progress)
    results = _exp1_results(per_seed, first, sd_vs_k, test, seeds, n_samples, n_iter, PAPER_RESAMPLE, t_ig)
    atomic_write_text(out / "results.json", json.dumps(results, indent=1, allow_nan=False) + "\n")
    atomic_write_text(out / "report.md", _exp1_report(results))
    if figures:
        results["figures"] = _exp1_figures(out, results, first, test)
        atomic_write_text(out / "results.json", json.dumps(results, indent=1, allow_nan=False) + "\n")
        atomic_write_text(out / "report.md", _exp1_report(results))
    return results


_EXP1_ACTIONS = ["as", "ah", "h"]


def _exp1_seed(train, test, seed, n_samples, n_iter, resample, progress, log, t_ig, execution):
    """One model seed of Experiment 1: the first action after vision (Table 1, figure 5) and the sequences (figure 9)."""
    from .model import MHDP

    acts = _EXP1_ACTIONS
    J = test.n_objects
    _say(log, f"[exp1] seed {seed}: fitting the MHDP on {train.n_objects} objects ({n_iter} sweeps)")
    model = MHDP.paper(resample=resample, n_iter=n_iter, random_state=seed).fit(train, progress=progress)
    pos = {o: i for i, o in enumerate(model.object_ids_)}
    ref = np.array([model.training_argmax_[pos[o]] for o in test.object_ids])
    _say(log, f"[exp1] seed {seed}: sequential selection (greedy, lazy, random, best, worst, average)")
    ev = evaluate(model, test, ["v"], ["greedy", "lazy", "random", "best", "worst", "average"], **paper(n_samples),
                  random_state=seed, reference="twins", progress=progress, **execution)
    ap = ModelPerception(model, settings=RecognitionSettings.paper(n_samples=n_samples), random_state=seed)
    # the protocol's recognitions again (same object seeds, same posteriors) for the first-action analysis
    caches = []
    for j in range(J):
        c = ap.cache(ev.object_seeds[0][j])
        c.add(test.observation(j))
        caches.append(c)
    rng = np.random.default_rng([seed, 1])
    ig = np.zeros((J, 3))
    ig_se = np.zeros((J, 3))
    kl_v = np.zeros(J)
    kl_after = np.zeros((J, 3))
    hit = {k: np.zeros(J, bool) for k in _KEYS}
    fixed = {a: np.zeros(J, bool) for a in acts}
    bar = _bar(J, f"exp1 seed {seed}: first action", progress)
    for j in range(J):
        c = caches[j]
        full = c(frozenset(["v", "as", "ah", "h"])).posterior
        rv = c(frozenset(["v"]))
        for i, a in enumerate(acts):
            t0 = time.perf_counter()
            est = ap.set_gain(rv, [a], random_state=rng)
            t_ig.append(time.perf_counter() - t0)
            ig[j, i], ig_se[j, i] = est.value, est.stderr
            pa = c(frozenset(["v", a])).posterior
            kl_after[j, i] = kl_divergence(full, pa)
            fixed[a][j] = np.argmax(pa) == ref[j]
        kl_v[j] = kl_divergence(full, rv.posterior)
        order = np.argsort(ig[j], kind="stable")  # ascending IG: min, mid, max
        hit["v_only"][j] = np.argmax(rv.posterior) == ref[j]
        for key, i in zip(("v_ig_min", "v_ig_mid", "v_ig_max"), order):
            hit[key][j] = np.argmax(c(frozenset(["v", acts[i]])).posterior) == ref[j]
        hit["full"][j] = np.argmax(full) == ref[j]
        bar.update(1)
    bar.close()
    rec = {
        "seed": seed,
        "n_categories": int(len(set(model.training_argmax_.tolist()))),
        "n_categories_with_tables": model.n_categories_,
        "training_argmax": model.training_argmax_.tolist(),
        "recognized": {k: int(v.sum()) for k, v in hit.items()},
        "recognized_objects": {k: [test.object_ids[j] for j in np.flatnonzero(v)] for k, v in hit.items()},
        "fixed_action": {a: int(v.sum()) for a, v in fixed.items()},
        "ig_max_is_best_action": float(np.mean(np.argmax(ig, axis=1) == np.argmin(kl_after, axis=1))),
        "mean_kl_after": {"v_only": float(kl_v.mean()),
                          **{k: float(np.mean(kl_after[np.arange(J), np.argsort(ig, axis=1, kind="stable")[:, i]]))
                             for i, k in enumerate(("v_ig_min", "v_ig_mid", "v_ig_max"))}},
        "kl_curves": {m: ev[m].kl for m in ev.methods},
        "accuracy_curves": {m: ev[m].accuracy for m in ev.methods},
        "ig_evaluations": {m: ev[m].ig_evaluations for m in ("greedy", "lazy")},
        "stopping": ev["greedy"].stopping,
    }
    return rec, dict(model=model, ap=ap, caches=caches, ig=ig, ig_se=ig_se, kl_v=kl_v, kl_after=kl_after, ev=ev)


def _exp1_sd_vs_k(model, test, sd_ks, sd_repeats, random_state, progress) -> dict:
    """Figure 12: SD of the IG estimate against K (object 15, vision only), the chain rerun each time."""
    acts = _EXP1_ACTIONS
    # the object's histogram is resampled once (as in the protocol); each repeat reruns the chain
    obj15 = model.prepare_observation(test.observation(14, ["v"]), np.random.default_rng([random_state, 15]))

    sd = {a: [] for a in acts}
    sd_virtual = {a: [] for a in acts}
    se_mean = {a: [] for a in acts}
    rng = np.random.default_rng([random_state, 12])
    bar = _bar(len(sd_ks) * sd_repeats, "exp1: IG SD against K (object 15)", progress)
    for K in sd_ks:
        apk = ModelPerception(model, settings=RecognitionSettings.paper(n_samples=int(K)), random_state=rng)
        vals = {a: [] for a in acts}
        ses = {a: [] for a in acts}
        for r in range(sd_repeats):
            rk = apk.recognize(obj15, random_state=rng, prepared=True)
            for a in acts:
                e = apk.set_gain(rk, [a], random_state=rng)
                vals[a].append(e.value)
                ses[a].append(e.stderr)
            bar.update(1)
        rk = apk.recognize(obj15, random_state=rng, prepared=True)
        for a in acts:
            sd[a].append(float(np.std(vals[a], ddof=1)))
            se_mean[a].append(float(np.mean(ses[a])))
            sd_virtual[a].append(float(np.std([apk.set_gain(rk, [a], random_state=rng).value for _ in range(min(sd_repeats, 30))], ddof=1)))
    bar.close()
    return {"k": list(map(int, sd_ks)), "sd": sd, "sd_virtual_only": sd_virtual, "mean_stderr": se_mean,
            "repeats": sd_repeats, "object": test.object_ids[14]}


def _exp1_results(per_seed, first, sd_vs_k, test, seeds, n_samples, n_iter, resample, t_ig) -> dict:
    acts = _EXP1_ACTIONS
    model, ap0 = first["model"], first["ap"]
    recognized = {k: _mean_sd([r["recognized"][k] for r in per_seed]) for k in _KEYS}
    methods = per_seed[0]["kl_curves"].keys()
    kl_curves = {m: np.mean([r["kl_curves"][m] for r in per_seed], axis=0).tolist() for m in methods}
    kl_sd = {m: np.std([r["kl_curves"][m] for r in per_seed], axis=0, ddof=1).tolist() if seeds > 1 else None for m in methods}
    results = {
        "experiment": "exp1",
        "settings": {"seeds": seeds, "n_samples": n_samples, "n_iter": n_iter, "resample": resample,
                     "lam": model.lam_, "gamma": model.gamma_, "alpha0": model.alpha0_, "weights": model.weights_,
                     "n_chains": ap0.n_chains, "burn_in": ap0.burn_in},
        "paper": PAPER_EXP1,
        "recognized": recognized,
        "fixed_action": {a: _mean_sd([r["fixed_action"][a] for r in per_seed]) for a in acts},
        "ig_max_is_best_action": _mean_sd([r["ig_max_is_best_action"] for r in per_seed]),
        "mean_kl_after": {k: _mean_sd([r["mean_kl_after"][k] for r in per_seed]) for k in per_seed[0]["mean_kl_after"]},
        "kl_curves": kl_curves,
        "kl_curves_sd": kl_sd,
        "accuracy_curves": {m: np.mean([r["accuracy_curves"][m] for r in per_seed], axis=0).tolist() for m in methods},
        "ig_evaluations": {m: _mean_sd([r["ig_evaluations"][m]["mean"] for r in per_seed]) for m in ("greedy", "lazy")},
        "stopping": _mean_stopping([r["stopping"] for r in per_seed]),
        "n_categories": _mean_sd([r["n_categories"] for r in per_seed])["mean"],
        "n_categories_per_seed": [r["n_categories"] for r in per_seed],
        "ig_seconds_median": float(np.median(t_ig)),
        "ig_sd_vs_k": sd_vs_k,
        "first_seed": {
            "ig": first["ig"].tolist(), "ig_stderr": first["ig_se"].tolist(), "kl_v_only": first["kl_v"].tolist(),
            "kl_after": first["kl_after"].tolist(), "actions": acts,
            "category_posterior": model.category_posterior_.tolist(),
            "greedy_sequences": first["ev"]["greedy"].sequences,
            "lazy_sequences": first["ev"]["lazy"].sequences,
        },
        "per_seed": per_seed,
    }
    return results


def _exp1_figures(out, res, first, test):
    f = {}
    fs = res["first_seed"]
    ids = [o.replace("object", "") for o in test.object_ids]
    f["categorisation"] = plots.posterior_map(np.asarray(fs["category_posterior"]), out / "fig04_categorisation.png",
                                              object_labels=test.object_ids)
    f["fig5"] = plots.first_action_panels(fs["kl_v_only"], fs["ig"], fs["kl_after"], fs["actions"], out / "fig05_first_action.png", ids)
    ig = np.asarray(fs["ig"])
    kla = np.asarray(fs["kl_after"])
    order = np.argsort(ig, axis=1, kind="stable")
    J = ig.shape[0]
    f["fig6"] = plots.kl_boxplot({"v only": fs["kl_v_only"], "IG.min": kla[np.arange(J), order[:, 0]],
                                  "IG.mid": kla[np.arange(J), order[:, 1]], "IG.max": kla[np.arange(J), order[:, 2]]},
                                 out / "fig06_kl_by_ig_rank.png")
    caches = first["caches"]
    for num, fig in ((8, "fig7"), (12, "fig8")):
        c = caches[num - 1]
        rows = {"v": c(frozenset(["v"])).posterior}
        for a in fs["actions"]:
            rows[f"v+{a}"] = c(frozenset(["v", a])).posterior
        rows["full"] = c(frozenset(["v", "as", "ah", "h"])).posterior
        f[fig] = plots.posterior_steps(rows, out / f"{fig.replace('fig', 'fig0')}_object{num}_posteriors.png",
                                       title=f"Object {num}: posterior after each action")
    f["fig9"] = plots.kl_curves({m: res["kl_curves"][m] for m in ("greedy", "lazy", "best", "worst", "average", "random")},
                                out / "fig09_kl_curves.png", sd=res["kl_curves_sd"], title="Experiment 1: KL to the final state per step")
    ev = first["ev"]
    g10 = ev["greedy"]["gains"][9]
    f["fig10"] = plots.ig_steps(g10, fs["actions"], out / "fig10_object10_ig_steps.png", title="Object 10: IG per greedy step")
    seq = ev["greedy"]["sequences"][9]
    c = caches[9]

    def path(order):
        taken, rows = [], [c(frozenset(["v"])).posterior]
        for a in order:
            taken.append(a)
            rows.append(c(frozenset(["v", *taken])).posterior)
        return np.asarray(rows)

    f["fig11"] = plots.posterior_steps({f"greedy {'>'.join(seq)}": path(seq), f"reverse {'>'.join(seq[::-1])}": path(seq[::-1])},
                                       out / "fig11_object10_orders.png", title="Object 10: posterior over the greedy order and its reverse")
    sdk = res["ig_sd_vs_k"]
    f["fig12"] = plots.ig_sd_vs_k(sdk["k"], sdk["sd"], out / "fig12_ig_sd_vs_k.png", stderr=sdk["mean_stderr"],
                                  title=f"SD of the IG estimate, {sdk['object']} (v only), {sdk['repeats']} repeats")
    return {k: str(v.name) for k, v in f.items()}


def _mean_stopping(runs):
    """Average the stopping-rule replays of several seeds."""
    out = {}
    for rule in runs[0]:
        if rule == "run_to_end":
            out[rule] = {k: float(np.mean([r[rule][k] for r in runs])) for k in runs[0][rule]}
        else:
            out[rule] = {t: {k: float(np.mean([r[rule][t][k] for r in runs])) for k in runs[0][rule][t]} for t in runs[0][rule]}
    return out


def _stopping_lines(st, n_steps):
    end = st["run_to_end"]
    lines = ["| rule | actions saved (of %d) | KL to the final state | accuracy |" % n_steps, "|---|---|---|---|",
             f"| run to the end | 0 | {end['kl']:.3f} | {end['accuracy']:.2f} |"]
    for rule, name in (("gain_below", "best IG < {} nats"), ("confidence_above", "top category p > {}")):
        for t, r in st[rule].items():
            lines.append(f"| {name.format(t)} | {r['actions_saved']:.2f} | {r['kl']:.3f} | {r['accuracy']:.2f} |")
    return lines


def _items(d) -> str:
    """``{"v": 100, "as": 80}`` as ``v = 100, as = 80`` (a dict or list is never shown as Python writes it)."""
    if isinstance(d, dict):
        return ", ".join(f"{k} = {_items(v)}" for k, v in d.items())
    if isinstance(d, (list, tuple)):
        return ", ".join(map(_items, d))
    return f"{d:.4g}" if isinstance(d, float) else str(d)


def _fmt(ms):
    return f"{ms['mean']:.1f} ± {ms['sd']:.1f}"


def _exp1_report(res) -> str:
    p = PAPER_EXP1["recognized"]
    r = res["recognized"]
    st = res["settings"]
    lines = [
        "# Experiment 1 (real robot data, 17 objects) — reproduction",
        "",
        f"Settings: {st['seeds']} model seeds, K = {st['n_samples']} samples ({st['n_chains']} chains), {st['n_iter']} Gibbs sweeps, "
        f"N^m: {_items(st['resample'])}; w^m = 1, lambda = {_items(st['lam'])}, gamma = {_items(st['gamma'])}, alpha0: {_items(st['alpha0'])}.",
        "",
        "## Table 1: objects recognised (argmax category = training twin's), of 17",
        "",
        "| | v only | v+IG.min | v+IG.mid | v+IG.max | full |",
        "|---|---|---|---|---|---|",
        "| paper | " + " | ".join(str(p[k]) for k in _KEYS) + " |",
        "| ours (mean ± sd over seeds) | " + " | ".join(_fmt(r[k]) for k in _KEYS) + " |",
        "",
        "Best fixed action (always the same second action): "
        + ", ".join(f"v+{a}: {_fmt(v)}" for a, v in res["fixed_action"].items())
        + f". IG.max was the action with the lowest KL after it for {100 * res['ig_max_is_best_action']['mean']:.0f}% of the objects.",
        "",
        "Mean KL to the final state: " + ", ".join(f"{k}: {v['mean']:.3f}" for k, v in res["mean_kl_after"].items()) + " (figure 6).",
        "",
        f"Categories found: {_items(res['n_categories_per_seed'])} (objects' argmax categories per seed).",
        "",
        "## Figure 9: mean KL to the final state per step",
        "",
        "| method | " + " | ".join(f"step {i}" for i in range(len(res["kl_curves"]["greedy"]))) + " |",
        "|---|" + "---|" * len(res["kl_curves"]["greedy"]),
    ]
    for m, y in res["kl_curves"].items():
        lines.append(f"| {m} | " + " | ".join(f"{v:.3f}" for v in y) + " |")
    sdk = res["ig_sd_vs_k"]
    lines += [
        "",
        f"IG evaluations per object: greedy {_fmt(res['ig_evaluations']['greedy'])}, lazy {_fmt(res['ig_evaluations']['lazy'])} "
        "(lazy takes the last remaining action without evaluating it).",
        "",
        f"## Figure 12: SD of the IG estimate against K ({sdk['object']}, v only, {sdk['repeats']} repeats, chain rerun each time)",
        "",
        "| action | " + " | ".join(f"K={k}" for k in sdk["k"]) + " |",
        "|---|" + "---|" * len(sdk["k"]),
    ]
    for a in sdk["sd"]:
        lines.append(f"| {a} SD | " + " | ".join(f"{v:.4f}" for v in sdk["sd"][a]) + " |")
        lines.append(f"| {a} mean stderr | " + " | ".join(f"{v:.4f}" for v in sdk["mean_stderr"][a]) + " |")
        lines.append(f"| {a} SD, virtual obs. only | " + " | ".join(f"{v:.4f}" for v in sdk["sd_virtual_only"][a]) + " |")
    lines += ["", f"One IG evaluation (K = {st['n_samples']}, posterior samples given): median {1000 * res['ig_seconds_median']:.1f} ms (paper: under 1 s).", ""]
    lines += ["## Stopping rules replayed on greedy's runs (beyond the paper; mean over seeds)", ""]
    lines += _stopping_lines(res["stopping"], 3) + [""]
    if "figures" in res:
        lines += ["## Figures", ""] + [f"- {k}: `{v}`" for k, v in res["figures"].items()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# Experiment 2
# ---------------------------------------------------------------------------


def exp2(out, seeds: int = 1, n_samples: int = 5000, n_iter: int = 200, progress: bool = True, random_state: int = 0,
         objects=None, figures: bool = True, methods=("greedy", "lazy", "random"), log=None, workers: int | None = 1,
         backend: str = "processes", ray_address: str | None = None, threads: int | None = None) -> dict:
    """Section 6: synthetic data (21 classes, 63 objects, 20 modalities), starting from modality 1.

    ``results.json`` and ``report.md`` are written before the figures; ``log``
    (a callable taking a string) receives progress messages. ``workers``,
    ``backend``, ``ray_address`` and ``threads``: as for
    :func:`mhdp.protocol.evaluate` (the results do not depend on them).
    """
    from sklearn.metrics import adjusted_rand_score

    from .datasets import synthetic
    from .model import MHDP

    seeds = check_int("seeds", seeds, minimum=1)
    out = prepare_output_dir(out)
    per_seed = []
    first = None
    for s in range(seeds):
        seed = random_state + s
        data = synthetic(random_state=seed)
        _say(log, f"[exp2] seed {seed}: fitting the MHDP on {data.n_objects} synthetic objects, {len(data.modalities)} modalities")
        model = MHDP.paper(n_iter=n_iter, random_state=seed).fit(data, progress=progress)
        pure = data.labels < data.n_pure
        ari = adjusted_rand_score(data.labels[pure], model.training_argmax_[pure])
        _say(log, f"[exp2] seed {seed}: {len(set(model.training_argmax_.tolist()))} categories, ARI on pure objects {ari:.3f}; "
             f"selecting actions for {data.n_objects if objects is None else len(objects)} objects")
        ev = evaluate(model, data, ["m1"], list(methods), **paper(n_samples), random_state=seed, objects=objects,
                      progress=progress, reference="twins", workers=workers, backend=backend,
                      ray_address=ray_address, threads=threads)
        rec = {
            "seed": seed,
            "n_categories": int(len(set(model.training_argmax_.tolist()))),
            "ari_pure": float(ari),
            "stopping": ev["greedy"].stopping if "greedy" in ev else None,
            "kl_curves": {m: ev[m]["kl"] for m in methods},
            "accuracy_curves": {m: ev[m]["accuracy"] for m in methods},
            "ig_evaluations": {m: ev[m]["ig_evaluations"] for m in methods if m != "random"},
        }
        per_seed.append(rec)
        if first is None:
            first = dict(model=model, ev=ev, data=data)
    model, ev, data = first["model"], first["ev"], first["data"]
    results = {
        "experiment": "exp2",
        "settings": {"seeds": seeds, "n_samples": n_samples, "n_iter": n_iter, "lam": model.lam_, "gamma": model.gamma_,
                     "alpha0": model.alpha0_["m1"], "n_bins": int(model.dims_["m1"]), "objects": ev.objects},
        "paper": PAPER_EXP2,
        "n_categories": _mean_sd([r["n_categories"] for r in per_seed])["mean"],
        "n_categories_per_seed": [r["n_categories"] for r in per_seed],
        "ari_pure": _mean_sd([r["ari_pure"] for r in per_seed]),
        "kl_curves": {m: np.mean([r["kl_curves"][m] for r in per_seed], axis=0).tolist() for m in methods},
        "accuracy_curves": {m: np.mean([r["accuracy_curves"][m] for r in per_seed], axis=0).tolist() for m in methods},
        "ig_evaluations": {m: {"mean": float(np.mean(sum((r["ig_evaluations"][m]["per_object"] for r in per_seed), []))),
                               "sd": float(np.std(sum((r["ig_evaluations"][m]["per_object"] for r in per_seed), []), ddof=1))}
                           for m in methods if m != "random"},
        "kl_area": {m: float(np.sum(np.mean([r["kl_curves"][m] for r in per_seed], axis=0))) for m in methods},
        "stopping": _mean_stopping([r["stopping"] for r in per_seed]) if "greedy" in methods else None,
        "first_seed": {"category_posterior": model.category_posterior_.tolist(),
                       "sequences": {m: ev[m]["sequences"] for m in methods}},
        "per_seed": per_seed,
    }
    atomic_write_text(out / "results.json", json.dumps(results, indent=1, allow_nan=False) + "\n")
    atomic_write_text(out / "report.md", _exp2_report(results))
    if figures:
        f = {}
        f["fig13"] = str(plots.posterior_map(model.category_posterior_, out / "fig13_categorisation.png",
                                             title="Experiment 2: P(k | X_j) of the 63 objects").name)
        f["fig14"] = str(plots.kl_curves(results["kl_curves"], out / "fig14_kl_curves.png",
                                         title="Experiment 2: KL to the final state per step").name)
        ids = ev.objects
        if "object51" in ids:
            oi = ids.index("object51")
            rows = {m: np.asarray(ev[m]["posteriors"][oi]) for m in methods}
            f["fig15"] = str(plots.posterior_steps(rows, out / "fig15_object51_posteriors.png",
                                                   title="Object 51 (mixed): posterior per step").name)
        results["figures"] = f
        atomic_write_text(out / "results.json", json.dumps(results, indent=1, allow_nan=False) + "\n")
        atomic_write_text(out / "report.md", _exp2_report(results))
    return results


def _exp2_report(res) -> str:
    st = res["settings"]
    ige = res["ig_evaluations"]
    lines = [
        "# Experiment 2 (synthetic data) — reproduction",
        "",
        f"Settings: {st['seeds']} data/model seeds, {len(st['objects'])} objects, K = {st['n_samples']}, {st['n_iter']} sweeps, "
        f"{st['n_bins']} bins per modality (the paper does not say), lambda = {_items(st['lam'])}, gamma = {_items(st['gamma'])}, alpha0: {_items(st['alpha0'])}.",
        "",
        "| | paper | ours |",
        "|---|---|---|",
        f"| categories formed | 14 | {_items(res['n_categories_per_seed'])} |",
    ]
    if "lazy" in ige:
        lines.append(f"| IG evaluations, lazy greedy (per object, L = 1..19) | 71.7 (SD 5.2) | {ige['lazy']['mean']:.1f} (SD {ige['lazy']['sd']:.1f}) |")
    if "greedy" in ige:
        lines.append(f"| IG evaluations, greedy | 190 | {ige['greedy']['mean']:.0f} |")
    lines += [
        f"| adjusted Rand index, pure objects | — | {res['ari_pure']['mean']:.3f} |",
        "",
        "Lazy greedy takes the last remaining action without evaluating it (greedy's 190 includes that last evaluation).",
        "",
        "## Figure 14: mean KL to the final state per step (step 0 = modality 1 only)",
        "",
        "| method | area under the curve | " + " | ".join(str(i) for i in range(0, len(next(iter(res["kl_curves"].values()))), 2)) + " |",
        "|---|---|" + "---|" * len(range(0, len(next(iter(res["kl_curves"].values()))), 2)),
    ]
    for m, y in res["kl_curves"].items():
        lines.append(f"| {m} | {res['kl_area'][m]:.2f} | " + " | ".join(f"{v:.3f}" for v in y[::2]) + " |")
    if res.get("stopping"):
        lines += ["", "## Stopping rules replayed on greedy's runs (beyond the paper)", ""]
        lines += _stopping_lines(res["stopping"], len(next(iter(res["kl_curves"].values()))) - 1)
    if "figures" in res:
        lines += ["", "## Figures", ""] + [f"- {k}: `{v}`" for k, v in res["figures"].items()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# Beyond the paper: actions that yield several modalities
# ---------------------------------------------------------------------------


def bundled(out, seeds: int = 3, n_samples: int = 2000, n_iter: int = 200, progress: bool = True, random_state: int = 0,
            figures: bool = True, log=None, workers: int | None = 1, backend: str = "processes",
            ray_address: str | None = None, threads: int | None = None) -> dict:
    """Actions that yield two modalities each: their joint IG against treating the modalities separately.

    On :func:`mhdp.datasets.bundled_actions` data, greedy selection from the
    uninformative ``start`` modality values every action by (a) the joint IG
    of its modalities, (b) the sum of their single IGs and (c) the largest
    single IG (the two ways of treating them as separate actions when they
    can only be had together). Reports the KL curves, the accuracy and the
    first action chosen. ``workers``, ``backend``, ``ray_address`` and
    ``threads``: as for :func:`mhdp.protocol.evaluate` (the results do not
    depend on them).
    """
    from .datasets import bundled_actions
    from .model import MHDP

    seeds = check_int("seeds", seeds, minimum=1)
    out = prepare_output_dir(out)
    rules = ("joint", "sum", "max")
    per_seed = []
    for s in range(seeds):
        seed = random_state + s
        data = bundled_actions(random_state=seed)
        _say(log, f"[bundled] seed {seed}: fitting {data.n_objects} objects, actions "
                  + "; ".join(f"{a} = {'+'.join(v)}" for a, v in data.actions.items()))
        model = MHDP.paper(n_iter=n_iter, random_state=seed).fit(data, progress=progress)
        rec = {"seed": seed, "n_categories": model.n_categories_}
        for rule in rules:
            ev = evaluate(model, data, ["start"], ["greedy"], actions=data.actions, **paper(n_samples), random_state=seed,
                          combine=rule, progress=progress, reference="twins", workers=workers, backend=backend,
                          ray_address=ray_address, threads=threads)
            g = ev["greedy"]
            rec[rule] = {"kl": g.kl, "accuracy": g.accuracy,
                         "first_action": {a: float(np.mean([q[0] == a for q in g.sequences])) for a in data.actions}}
        per_seed.append(rec)
    res = {"experiment": "bundled", "settings": {"seeds": seeds, "n_samples": n_samples, "n_iter": n_iter,
                                                 "actions": {a: list(v) for a, v in data.actions.items()}},
           "kl_curves": {r: np.mean([p[r]["kl"] for p in per_seed], axis=0).tolist() for r in rules},
           "accuracy_curves": {r: np.mean([p[r]["accuracy"] for p in per_seed], axis=0).tolist() for r in rules},
           "first_action": {r: {a: float(np.mean([p[r]["first_action"][a] for p in per_seed])) for a in data.actions} for r in rules},
           "per_seed": per_seed}
    lines = ["# Actions that yield several modalities", "",
             f"Data: `mhdp.datasets.bundled_actions`, {seeds} seeds, K = {n_samples}, greedy from `start`. Actions: "
             + ", ".join(f"{a} = {'+'.join(v)}" for a, v in data.actions.items()) + ".", "",
             "| action value | KL after 1 action | KL after 2 | accuracy after 1 | first action chosen |", "|---|---|---|---|---|"]
    for r in rules:
        fa = ", ".join(f"{a} {100 * v:.0f}%" for a, v in res["first_action"][r].items() if v > 0)
        lines.append(f"| {r} | {res['kl_curves'][r][1]:.3f} | {res['kl_curves'][r][2]:.3f} | {res['accuracy_curves'][r][1]:.2f} | {fa} |")
    res["report"] = "\n".join(lines) + "\n"
    atomic_write_text(out / "results.json", json.dumps(res, indent=1, allow_nan=False) + "\n")
    atomic_write_text(out / "report.md", res["report"])
    if figures:
        res["figures"] = {"kl": str(plots.kl_curves(res["kl_curves"], out / "bundled_kl_curves.png",
                                                    title="Actions yielding two modalities: joint IG vs separate").name)}
        atomic_write_text(out / "results.json", json.dumps(res, indent=1, allow_nan=False) + "\n")
    return res


# ---------------------------------------------------------------------------
# Demo and CLI
# ---------------------------------------------------------------------------


def summary(res) -> str:
    """A few lines for a terminal: the headline numbers of a reproduction (its report.md has the rest)."""
    exp = res.get("experiment")
    lines = []
    if exp == "exp1":
        r, p = res["recognized"], PAPER_EXP1["recognized"]
        lines.append("objects recognised of 17, v only / +IG.min / +IG.mid / +IG.max / full: "
                     + " / ".join(f"{r[k]['mean']:.1f}" for k in _KEYS) + "  (paper: " + " / ".join(str(p[k]) for k in _KEYS) + ")")
        lines.append(f"categories per seed: {_items(res['n_categories_per_seed'])}")
    elif exp == "exp2":
        ige = res["ig_evaluations"]
        lines.append(f"categories formed: {_items(res['n_categories_per_seed'])} (paper 14); ARI on pure objects "
                     f"{res['ari_pure']['mean']:.3f}")
        if "lazy" in ige and "greedy" in ige:
            lines.append(f"IG evaluations per object: lazy greedy {ige['lazy']['mean']:.1f}, greedy {ige['greedy']['mean']:.0f} "
                         "(paper 71.7 and 190)")
    elif exp == "bundled":
        lines.append("KL after one action, joint / sum / max: "
                     + " / ".join(f"{res['kl_curves'][r][1]:.3f}" for r in ("joint", "sum", "max")))
    return "\n".join(lines)


def demo(out="mhdp-demo", seed: int = 0, quick: bool = False, progress: bool = True, log=None) -> tuple:
    """``mhdp demo``: a short Experiment 2 on built-in synthetic data, with figures.

    Fits all 63 synthetic objects, then runs greedy, lazy greedy and random
    selection from modality 1 on one object of each of the 21 classes
    (``quick``: 7 objects) at K = 1,000.

    Returns
    -------
    (dict, str)
        The results (as :func:`exp2`) and a plain-text summary.
    """
    t0 = time.perf_counter()
    # one object of each class (quick: of every third class), mixed object 51 (index 50) among them
    objects = list(range(2, 63, 3)) if not quick else list(range(5, 63, 9))
    res = exp2(out, seeds=1, n_samples=1000, n_iter=150, progress=progress, random_state=seed, objects=objects, log=log)
    ige = res["ig_evaluations"]
    kl = res["kl_curves"]
    lines = ["MHDP on the built-in synthetic data (paper, section 6): 63 objects of 21 classes, 20 modalities",
             f"  categories found: {res['n_categories_per_seed'][0]} (14 pure classes planted; paper found 14); "
             f"adjusted Rand index on pure objects: {res['ari_pure']['mean']:.3f}",
             f"  active perception from modality 1 on {len(objects)} objects, K = 1000 samples:",
             "  method   KL@0    KL@1    KL@3    KL@5    area   IG evaluations per object"]
    for m in ("greedy", "lazy", "random"):
        y = kl[m]
        ev = f"{ige[m]['mean']:.1f} (sd {ige[m]['sd']:.1f})" if m in ige else "0"
        lines.append(f"  {m:<7s} {y[0]:6.3f}  {y[1]:6.3f}  {y[3]:6.3f}  {y[5]:6.3f}  {res['kl_area'][m]:6.2f}   {ev}")
    if "lazy" in ige and "greedy" in ige:
        saved = 1 - ige["lazy"]["mean"] / ige["greedy"]["mean"]
        lines.append(f"  lazy greedy saved {100 * saved:.0f}% of greedy's IG evaluations (paper: 71.7 vs 190, 62%)")
    lines.append(f"  wrote results.json, report.md and figures {', '.join(res.get('figures', {}).values())} "
                 f"in {Path(out).resolve()}  ({time.perf_counter() - t0:.0f} s)")
    return res, "\n".join(lines)
