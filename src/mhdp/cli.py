"""The ``mhdp`` command line: every parser and every print of the package.

The commands are a thin face over the library (nothing below imports this
module). Every error about the user's input is printed as one line,
``mhdp: error: ...``, with exit status 2 and no traceback; checks that can be
made before a long computation (output paths, option values) are made first.
``--json [FILE]`` means the same everywhere: JSON to FILE, or to standard
output when no file (or ``-``) is given; its floats are the computed values at
full precision (the shortest text that reads back as the same double: a value
like 0.09449999999999999 is that double, not noise), and only the text output
rounds. ``--seed`` defaults to 0 everywhere; ``-o/--output`` names what a
command writes and ``-q`` silences its progress and notes. Away from a
terminal, progress is a line on standard error every few seconds
(:mod:`mhdp._progress`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from ._validation import printable as _safe
from ._version import __version__
from .errors import InputError

__all__ = ["main", "build_parser"]


# ------------------------------------------------------------------ helpers


def _kv_list(text, cast, what: str, sep: str = ",", example: str = "v=100,as=80") -> dict:
    """Parse ``a=1,b=2`` (items split on ``sep``); refuse repeated keys and bad values."""
    out = {}
    if text is None:
        return out
    for item in text.split(sep):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise InputError(f"{what}: expected name=value pairs like {example}, got {item!r}")
        k, v = (x.strip() for x in item.split("=", 1))
        if not k:
            raise InputError(f"{what}: a name is missing in {item!r}")
        if k in out:
            raise InputError(f"{what}: {k!r} is given twice")
        try:
            out[k] = cast(v)
        except ValueError:
            raise InputError(f"{what}: {v!r} is not a valid value for {k!r}") from None
    return out


def _number(what, positive=False, integer=False, maximum=None):
    """An argparse type: a finite number (> 0 with ``positive``), at most ``maximum``."""

    def parse(text):
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if integer else 'a number'}") from None
        if not np.isfinite(v) or (positive and v <= 0):
            raise argparse.ArgumentTypeError(f"{text!r}: {what} must be a {'positive ' if positive else ''}finite number")
        if maximum is not None and v > maximum:
            raise argparse.ArgumentTypeError(f"{text!r}: {what} must be at most {maximum:g}")
        return v

    return parse


def _int_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum``, refused with the same message whatever the value."""

    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= {minimum}")
        return v

    return parse


_nonneg_int = _int_at_least(0)
_pos_int = _int_at_least(1)


def _names(text, what: str) -> list:
    names = [m.strip() for m in (text or "").split(",") if m.strip()]
    if not names:
        raise InputError(f"{what}: name at least one, e.g. v or v,h")
    if len(set(names)) != len(names):
        raise InputError(f"{what}: a name is given twice in {text!r}")
    return names


def _observed_arg(text) -> list:
    """``--observed`` of plan / evaluate: modality names, or ``none`` (nothing observed: the first action is chosen
    from the prior)."""
    return [] if (text or "").strip().lower() == "none" else _names(text, "--observed")


def _resample_arg(text):
    if text is None:
        return None
    if text.strip().lower() == "paper":
        from .data import PAPER_RESAMPLE

        return dict(PAPER_RESAMPLE)
    return _kv_list(text, int, "--resample")


def _alpha_arg(text):
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        return _kv_list(text, float, "--alpha0")


def _rule_arg(text, flag, rules, example, number=int):
    """A named rule of ``rules``, 'none' (None), one ``number`` for every modality, or per modality ``example``."""
    t = text.strip().lower()
    if t in rules:
        return t
    if t in ("none", "off"):
        return None
    if number is int and t.isdigit():
        return int(t)
    if number is not int:
        try:
            return number(t)
        except ValueError:
            pass
    if "=" not in t:
        raise InputError(f"{flag}: {text!r} is none of {', '.join(rules)}, none, a number, or {example}")
    return _kv_list(text, number, flag)


def _temper_arg(text):
    """``--temper``: 'none', 'labels', one temperature in (0, 1] for every modality, or v=0.5,h=0.3."""
    return _rule_arg(text, "--temper", ("labels",), "v=0.5,h=0.3", number=float)


def _actions_arg(text):
    """``shake=as+h;hit=ah`` -> {"shake": ("as", "h"), "hit": ("ah",)}."""
    if not text:
        return None
    return _kv_list(text, lambda mods: tuple(m.strip() for m in mods.split("+") if m.strip()), "--actions", sep=";",
                    example="shake=as+h;hit=ah") or None


def _load_model(path):
    from .model import MHDP

    return MHDP.load(path)


def _json_target(arg):
    """Check a ``--json`` target before any work; None = no JSON, '-' = stdout."""
    if arg not in (None, "-"):
        from .util import check_output_file

        check_output_file(arg)
    return arg


def _emit_json(doc, target) -> None:
    from .util import atomic_write_text, dumps_strict

    text = dumps_strict(doc, indent=2)
    if target == "-":
        print(text)
    else:
        atomic_write_text(target, text + "\n")


def _n(n, word: str, plural: str | None = None) -> str:
    """``1 object``, ``3 objects``: a count and its noun."""
    return f"{n} {word if n == 1 else plural or word + 's'}"


def _log(msg) -> None:
    print(msg, file=sys.stderr, flush=True)


def _one_object_folder(p: Path) -> bool:
    """A folder holding one object: only ``<modality>.csv`` files of one row each."""
    files = [q for q in p.iterdir() if not q.name.startswith(".")]
    if not files or any(q.suffix != ".csv" or "_" in q.stem or not q.is_file() for q in files):
        return False
    try:
        return all(sum(1 for ln in q.read_text(encoding="utf-8-sig").splitlines() if ln.strip(" ,\t")) == 1 for q in files)
    except (OSError, UnicodeDecodeError):
        return True  # let the loader name the file


def _load_new_objects(paths, dims, layout="auto"):
    """Objects for recognize / plan: histogram files, one-object folders, or a folder (dataset) of several objects
    (any folder when ``layout`` is given).

    In the order given: the arguments' order, and a dataset folder's own (objects.txt) order inside it; files
    ``<name>_<modality>.csv`` of one object are one object, where its first file is.
    """
    from .data import load_dataset, load_objects

    parts, single = [], []  # parts[i]: the objects of argument i (a dataset folder) or None (files, loaded below)
    for p in map(Path, paths):
        if p.is_dir() and (layout != "auto" or not _one_object_folder(p)):
            ds = load_dataset(p, split="test", dims=dims, layout=layout)
            parts.append([(oid, {m: ds.counts[m][j] for m in ds.observed_modalities(j)}) for j, oid in enumerate(ds.object_ids)])
        else:
            parts.append(None)
            single.append(p)
    loaded = load_objects(single, dims=dims) if single else []
    # where each loaded object's first file or folder stands among the arguments
    first = {}
    for i, p in enumerate(map(Path, paths)):
        if parts[i] is None:
            first.setdefault(p.name if p.is_dir() else p.stem.rsplit("_", 1)[0], i)
    order = sorted(range(len(loaded)), key=lambda k: (first.get(loaded[k][0], len(paths)), k))
    by_arg = {}
    for k in order:
        by_arg.setdefault(first.get(loaded[k][0], len(paths)), []).append(loaded[k])
    out = []
    for i in range(len(paths) + 1):
        out.extend(parts[i] if i < len(paths) and parts[i] is not None else by_arg.get(i, []))
    return out


def _has_labels(labels) -> bool:
    """Labels that say something: -1 is "no label", so an array of -1 only is no labels at all."""
    return labels is not None and bool(np.any(np.asarray(labels) >= 0))


# ---------------------------------------------------------------- commands


def _ensemble_outputs(output, n_models: int) -> list:
    """``mhdp fit -o M.npz --ensemble C``: M.npz (the seed's own model), then M-1.npz ... M-(C-1).npz."""
    from pathlib import Path

    out = Path(output)
    return [out] + [out.with_name(f"{out.stem}-{c}{out.suffix or '.npz'}") for c in range(1, n_models)]


def cmd_fit(args):
    from .data import load_dataset
    from .ensemble import ensemble_seeds
    from .model import MHDP
    from .representation import PRESETS, Representation
    from .util import check_output_file

    target = _json_target(args.json)
    outputs = _ensemble_outputs(args.output, args.ensemble)
    for path in outputs:
        check_output_file(path)
    weights = _kv_list(args.weights, float, "--weights") or None
    resample = _resample_arg(args.resample)
    alpha0 = _alpha_arg(args.alpha0)
    temper = _temper_arg(args.temper)
    rep = PRESETS[args.representation]
    if resample is not None:
        rep = Representation(balance=rep.balance, variables=rep.variables, resample=resample)
    ds = load_dataset(args.data, split=args.split, layout=args.layout)
    params = dict(n_iter=args.iterations, lam=args.lam, gamma=args.gamma, weights=weights, alpha0=alpha0,
                  representation=rep, resample_hyper=args.resample_hyper,
                  split_merge=args.split_merge if args.split_merge is not None
                  else 0 if args.representation == "paper" else MHDP().split_merge)
    # every model fitted (and tempered) before any is written
    models = [MHDP(random_state=s, **params).fit(ds, n_chains=args.chains, progress=not args.quiet)
              for s in ensemble_seeds(args.ensemble, args.seed)]
    if temper is not None:
        for model in models:
            model.temper(temper)
    from .util import collect_writes, write_files_atomically

    with collect_writes() as files:  # the ensemble is written as a set: every new model file, or none
        for model, path in zip(models, outputs):
            model.save(path)
    write_files_atomically(files)
    if not args.quiet:
        for model, path in zip(models, outputs):
            _log(f"fitted {_n(ds.n_objects, 'object')}, {_n(len(ds.modalities), 'modality', 'modalities')} "
                 f"({', '.join(map(_safe, ds.modalities))}): {_n(model.n_categories_, 'category', 'categories')}, "
                 f"{_n(model.n_tables_, 'table')}; wrote {path}")
            said = model.representation_.describe()
            if said:
                _log(f"representation {args.representation}: {_safe(said)}")
            if model.n_chains_ > 1:
                _log(f"{model.n_chains_} chains, kept chain {model.best_chain_} (best mean log joint over the last 10% of "
                     f"sweeps); agreement between chains: ARI {model.chain_ari_:.3f}")
        if len(models) > 1:
            from sklearn.metrics import adjusted_rand_score

            aris = [adjusted_rand_score(a.training_argmax_, b.training_argmax_)
                    for i, a in enumerate(models) for b in models[i + 1:]]
            _log(f"an ensemble of {len(models)} models (seeds {', '.join(str(m.random_state) for m in models)}); "
                 f"agreement between the models: ARI {np.mean(aris):.3f}. Use them together: mhdp serve "
                 f"{' '.join(str(p) for p in outputs)}, or mhdp plan {outputs[0]} OBJECT --ensemble "
                 f"{','.join(str(p) for p in outputs[1:])}")
    if target is not None:  # what mhdp info --json says of each file written
        _emit_json({"models": [{"file": str(path), **_info_doc(model)} for model, path in zip(models, outputs)]}, target)
    return 0


def _posterior_line(name, rec, top=3):
    p = rec.posterior
    order = np.argsort(-p)[:top]
    C = p.shape[0] - 1
    parts = [f"{'new' if k == C else k}: {p[k]:.3f}" for k in order]
    return f"{_safe(name)}: category {rec.argmax if rec.argmax < C else 'new'}  ({', '.join(parts)})  from {','.join(rec.modalities)}"


def _pick(model, name, obs, mods):
    if mods is None:
        return obs
    unknown = [m for m in mods if m not in model.dims_]
    if unknown:
        raise InputError(f"--observed: unknown modality {unknown[0]!r}; the model has {list(model.modalities_)}")
    missing = [m for m in mods if m not in obs or np.asarray(obs[m]).sum() == 0]
    if missing:
        raise InputError(f"object {_safe(name)!r} has no {missing[0]!r} histogram (it has {sorted(obs)})")
    return {m: obs[m] for m in mods}


def _settings(args):
    """The RecognitionSettings of ``--samples``, ``--resamples``, ``--calibrate`` and ``--target``."""
    from .active import RecognitionSettings

    return RecognitionSettings(n_samples=args.samples, n_resamples=args.resamples, calibrate=args.calibrate,
                               target=getattr(args, "target", "category"))


def cmd_recognize(args):
    from .active import ActivePerception

    target = _json_target(args.json)
    model = _load_model(args.model)
    objs = _load_new_objects(args.objects, model.dims_, args.layout)
    mods = None if args.observed is None else _names(args.observed, "--observed")
    ap = ActivePerception(model, settings=_settings(args))
    # recognised as mhdp plan, mhdp serve and a Session of the same seed recognise the object
    out = [(name, ap.recognize(_pick(model, name, obs, mods), random_state=args.seed)) for name, obs in objs]
    table = None
    if _has_labels(model.training_labels_):  # P(label | observed) = sum_k P(k | observed) P(label | k)
        from .labels import label_table

        table = label_table(model)
    if target is not None:  # always a list, one entry per object, in the order given
        docs = []
        for n, r in out:
            doc = {"object": n, "posterior": r.posterior.tolist(), "argmax": r.argmax, "modalities": list(r.modalities)}
            if table is not None:
                lp = table.posterior(r)
                doc.update(labels=table.labels.tolist(), label_posterior=lp.tolist(), label=int(table.labels[np.argmax(lp)]))
            docs.append(doc)
        _emit_json(docs, target)
    else:
        for n, r in out:
            line = _posterior_line(n, r)
            if table is not None:
                lp = table.posterior(r)
                top = np.argsort(-lp)[:3]
                line += "; labels " + ", ".join(f"{table.labels[i]}: {lp[i]:.3f}" for i in top)
            print(line)
    return 0


def _info_doc(model) -> dict:
    doc = {
        "n_categories": model.n_categories_,
        "training_argmax": model.training_argmax_.tolist(),
        "training_objects": model.object_ids_,
        "modalities": list(model.modalities_),
        "dims": model.dims_,
        "weights": model.weights_,
        "alpha0": model.alpha0_,
        "resample": model.resample_,
        "variables": dict(model.variables_),
        "temper": dict(model.temper_),
        "actions": model.actions_,
        "lam": model.lam_,
        "gamma": model.gamma_,
        "n_tables": model.n_tables_,
        "category_tables": model.category_tables_.tolist(),
        "objects_per_category": np.bincount(model.training_argmax_, minlength=model.n_categories_).tolist(),
        "seed": model.seed_,
    }
    trace = model.log_joint_
    doc["final_log_joint"] = float(trace[-1]) if len(trace) else None
    doc["n_iter"] = len(trace)
    labels = model.training_labels_
    if _has_labels(labels):  # all -1: no labels, as no labels.csv
        from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

        from .labels import label_evidence

        keep = np.asarray(labels) >= 0
        doc["ari"] = float(adjusted_rand_score(np.asarray(labels)[keep], model.training_argmax_[keep]))
        doc["nmi"] = float(normalized_mutual_info_score(np.asarray(labels)[keep], model.training_argmax_[keep]))
        doc["label_evidence"] = label_evidence(model)
        lab, am = np.asarray(labels), model.training_argmax_
        # per category: how many of its training objects carry each label (most frequent first)
        doc["category_labels"] = [
            {str(v): int(c) for v, c in sorted(zip(*np.unique(lab[(am == k) & keep], return_counts=True)),
                                               key=lambda vc: (-vc[1], vc[0]))}
            for k in range(model.n_categories_)]
    if model.n_chains_ > 1:
        doc.update(n_chains=model.n_chains_, best_chain=model.best_chain_, chain_ari=float(model.chain_ari_),
                   chain_log_joint=[float(x) for x in model.chain_log_joint_])
    doc["balance"] = model.balance_
    params = model._json_params()
    doc["representation"] = params["representation"]
    doc["balance_applied"] = model.balance_rule_  # "adaptive" resolved: the rule this fit applied
    doc["split_merge"] = int(params["split_merge"])
    return doc


def cmd_info(args):
    target = _json_target(args.json)
    model = _load_model(args.model)
    doc = _info_doc(model)
    if target is not None:
        _emit_json(doc, target)
        return 0
    print(f"{_n(model.n_categories_, 'category', 'categories')} over "
          f"{_n(len(model.object_ids_), 'training object')}")
    print("modality  bins  weight  alpha0  resampled to  balanced to  N^m (IG)  variables  temper")
    bal, var, temper = model.balance_, model.variables_, model.temper_
    for m in model.modalities_:
        n, b, v = model.resample_.get(m), bal.get(m), var.get(m)
        print(f"  {_safe(m):<8s}{model.dims_[m]:5d}  {model.weights_[m]:6.3g}  {model.alpha0_[m]:6.3g}  "
              f"{'-' if n is None else n:>12}  {'-' if b is None else b:>11}  {model.n_features(m):>8}  "
              f"{'-' if v is None else v:>9}  {temper.get(m, 1.0):6.3g}")
    if model.actions_:
        print("actions: " + "; ".join(f"{_safe(a)} = {'+'.join(map(_safe, v))}" for a, v in model.actions_.items()))
    tail = f", final log joint {doc['final_log_joint']:.1f} after {doc['n_iter']} sweeps" if doc["final_log_joint"] is not None else ""
    print(f"lambda {model.lam_:.4g}, gamma {model.gamma_:.4g}, {model.n_tables_} tables{tail}; seed {doc['seed']}")
    rep = doc["representation"]
    rep = rep if isinstance(rep, str) else "custom (" + ", ".join(f"{k} {v}" for k, v in rep.items()) + ")"
    applied = doc["balance_applied"]
    print(f"representation {_safe(rep)}{f' (balance {applied} here)' if applied else ''}; split-merge proposals per "
          f"sweep {doc['split_merge']}")
    if "ari" in doc:
        print(f"agreement with the training labels: ARI {doc['ari']:.3f}, NMI {doc['nmi']:.3f}")
        print("evidence for the labels' partition over the categories found, per modality (nats; < 0: the modality "
              "prefers the categories): " + ", ".join(f"{_safe(m)} {v:+.1f}" for m, v in doc["label_evidence"].items()))
    if "n_chains" in doc:
        print(f"chains: {doc['n_chains']}, kept {doc['best_chain']} (best mean log joint over the last 10% of sweeps); "
              f"agreement between chains ARI {doc['chain_ari']:.3f}; final log joint per chain "
              + ", ".join(f"{x:.4g}" for x in doc["chain_log_joint"]))
    for k in range(model.n_categories_):
        members = [_safe(o) for o, a in zip(model.object_ids_, model.training_argmax_) if a == k]
        labs = ""
        if "category_labels" in doc and doc["category_labels"][k]:
            labs = "  labels " + ", ".join(f"{_safe(v)}: {c}" for v, c in list(doc["category_labels"][k].items())[:5])
        print(f"  category {k}: {len(members)} object{'' if len(members) == 1 else 's'}  {' '.join(members[:12])}{' ...' if len(members) > 12 else ''}"
              f"{labs}")
    return 0


def _costs(args, actions, candidates):
    costs = _kv_list(args.costs, float, "--costs") or None
    if costs is not None:
        unknown = [a for a in costs if a not in actions]
        if unknown:
            raise InputError(f"--costs: unknown action {unknown[0]!r}; the actions are {list(actions)}")
        bad = [a for a, c in costs.items() if not np.isfinite(c) or c <= 0]
        if bad:
            raise InputError(f"--costs: the cost of {bad[0]!r} must be a positive finite number")
        missing = [a for a in candidates if a not in costs]
        if missing:
            raise InputError(f"--costs: no cost given for action {missing[0]!r}")
        costs = {a: costs[a] for a in candidates}
    if args.stop_confidence is not None and not 0 < args.stop_confidence <= 1:
        raise InputError("--stop-confidence must be in (0, 1]")
    return costs


def _stop_rule(args, budget=None):
    """The StopRule of ``--stop-gain``, ``--stop-confidence``, ``--time-budget`` (and a budget of actions)."""
    from .selection import StopRule

    return StopRule(gain=args.stop_gain, confidence=args.stop_confidence, budget=budget, time_budget=args.time_budget)


def _models(args, model) -> list:
    """The model and those named by ``--ensemble`` (a comma list of files), checked to be an ensemble."""
    if not args.ensemble:
        return [model]
    from .ensemble import check_ensemble

    files = [args.model] + _names(args.ensemble, "--ensemble")
    models = [model] + [_load_model(f) for f in files[1:]]
    try:
        return list(check_ensemble(models))
    except InputError as exc:
        names = ", ".join(f"{c} = {_safe(f)}" for c, f in enumerate(files))
        raise InputError(f"--ensemble: {exc} (models: {names})") from None


def cmd_plan(args):
    from ._validation import normalize_actions, remaining_actions
    from .active import ActivePerception, resample_agreement
    from .decision import DECISION_MC
    from .session import plan

    target = _json_target(args.json)
    model = _load_model(args.model)
    models = _models(args, model)
    objs = _load_new_objects(args.objects, model.dims_, args.layout)
    if len(objs) != 1:
        raise InputError(f"plan takes one object; the files hold {len(objs)}: "
                         f"{', '.join(_safe(n) for n, _ in objs[:5])}{', ...' if len(objs) > 5 else ''}")
    name, obs = objs[0]
    observed = _observed_arg(args.observed)
    obs = _pick(model, name, obs, observed)
    actions = normalize_actions(_actions_arg(args.actions) or model.actions_, model.modalities_)
    cand = remaining_actions(actions, observed)
    if not cand:
        raise InputError("every action's modalities are observed already: nothing to plan")
    costs = _costs(args, actions, cand)
    if args.stop_confidence is not None:
        raise InputError("--stop-confidence needs observations revealed as actions are taken: use mhdp evaluate or mhdp serve")
    mc = dataclasses.replace(DECISION_MC, indifference=args.indifference)
    ap = ActivePerception(models, actions, _settings(args), random_state=args.seed)
    stop = _stop_rule(args, budget=None if args.time_budget is not None else args.budget)
    caches = ap.caches(args.seed)
    for cache in caches:
        cache.add(obs)
    one = len(models) == 1
    res, single, rec = plan(ap, obs, stop, method=args.method, random_state=args.seed, costs=costs, cache=caches, mc=mc)
    # how often the first action wins over the object's resamples (one model: the resamples are its cache's)
    agree = (resample_agreement(ap.members[0], caches[0], res.sequence[0], cand, random_state=args.seed)
             if res.sequence and one else None)
    stop = {"gain": "stop_gain", "time": "budget", "budget": None, "exhausted": None, None: None}.get(res.stopped_by)
    doc = {"object": name, "observed": observed, "method": args.method, "plan": list(res.sequence),
           "gains": [float(g) for g in res.chosen_gains],
           "information_gain": {a: {"value": e.value, "stderr": e.stderr} for a, e in single.items()},
           "ig_evaluations": res.n_evaluations, "stopped_by": res.stopped_by, "stop": stop,
           "cost_spent": res.cost_spent, "posterior": rec.posterior.tolist(), "resamples": args.resamples,
           "target": args.target,
           "first_action_best_in_resamples": agree}
    if not one:
        doc.update({"ensemble": len(models), "posteriors": [c(c.observed).posterior.tolist() for c in caches],
                    "tied": list(res.ties.get(0, []))})
    if target is not None:
        _emit_json(doc, target)
        return 0
    cat = "new (not yet seen)" if rec.argmax == model.n_categories_ else rec.argmax
    belief = (f"category {cat} (p = {rec.posterior.max():.3f})" if one else
              f"an ensemble of {len(models)} models (the first model's category {cat}, p = {rec.posterior.max():.3f})")
    print(f"{_safe(name)}: observed {','.join(observed) or 'nothing (the prior)'}; {belief}")
    for a, e in sorted(single.items(), key=lambda kv: -kv[1].value):
        print(f"  IG({_safe(a)}) = {e.value:.4f} ± {e.stderr:.4f} nats" + ("" if one else " (mean over the models)"))
    if res.sequence:
        print(f"next: {' -> '.join(map(_safe, res.sequence))}  ({args.method}, {res.n_evaluations} IG evaluations)")
        if res.ties.get(0):
            print(f"  tied: {', '.join(map(_safe, res.ties[0]))}; the tie rule chose {_safe(res.sequence[0])}")
        if args.resamples > 1 and agree is not None:
            print(f"  {_safe(res.sequence[0])} has the highest IG in {agree:.0%} of {args.resamples} resamples of the object")
    if stop is not None:
        print(f"stop: {stop}")
    return 0


def cmd_evaluate(args):
    from ._validation import normalize_actions, remaining_actions
    from .active import ActivePerception
    from .decision import DECISION_MC, AdaptiveMC
    from .data import load_dataset
    from .protocol import evaluate

    target = _json_target(args.json)
    model = _load_model(args.model)
    models = _models(args, model)
    test = load_dataset(args.testdata, split="test", dims=model.dims_, layout=args.layout)
    methods = _names(args.methods, "--methods")
    initial = _observed_arg(args.observed)
    actions = normalize_actions(_actions_arg(args.actions) or model.actions_, model.modalities_)
    costs = _costs(args, actions, remaining_actions(actions, initial))
    mc = DECISION_MC if args.adaptive_mc is None else AdaptiveMC(target_se=args.adaptive_mc, max_draws=DECISION_MC.max_draws)
    mc = dataclasses.replace(mc, indifference=args.indifference)
    res = evaluate(ActivePerception(models, actions, _settings(args)), test, initial, methods, seeds=args.seeds,
                   random_state=args.seed, reference=args.reference, progress=not args.quiet, mc=mc, costs=costs,
                   stop=_stop_rule(args), **_execution(args))
    if target is not None:
        _emit_json(res.to_json(), target)
    if target != "-":
        print(res.to_text())
    return 0


def cmd_calibration(args):
    from .data import load_dataset
    from .diagnostics import information_calibration

    target = _json_target(args.json)
    model = _load_model(args.model)
    test = load_dataset(args.testdata, split="test", dims=model.dims_, layout=args.layout)
    initial = _names(args.observed, "--observed")
    res = information_calibration(model, test, initial, settings=_settings(args), random_state=args.seed,
                                  progress=not args.quiet, **_execution(args))
    res["accuracy_rule"] = "label-posterior" if res["accuracy_before"] is not None else None
    if target is not None:
        _emit_json(res, target)
    if target == "-":
        return 0

    def num(x, fmt="{:.3f}"):
        return "-" if x is None else fmt.format(x)

    print(f"information gain about the {res['target']} against what each action told, "
          f"{_n(len(res['objects']), 'test object')}, from {'+'.join(map(_safe, res['initial']))}:")
    print(f"  {'action':<12s} {'objects':>7s}  {'predicted (SE)':>16s}  {'realised (SE)':>16s}  {'ratio':>6s}  label accuracy after")
    for a, v in res["actions"].items():
        print(f"  {_safe(a):<12s} {v['n']:7d}  {num(v['predicted']):>7s} ({num(v['predicted_se'])})  "
              f"{num(v['realised']):>7s} ({num(v['realised_se'])})  {num(v['ratio'], '{:.2f}'):>6s}  "
              f"{num(v['accuracy_after'])}")
    tail = []
    if res["accuracy_before"] is not None:
        tail.append(f"label accuracy before any action {res['accuracy_before']:.3f}")
    if res["top_agreement"] is not None:
        tail.append(f"the action with the highest predicted gain told the most for {100 * res['top_agreement']:.0f}% "
                    "of the objects")
    if tail:
        print("; ".join(tail))
    if res["accuracy_before"] is not None:
        print("label accuracy: the most probable label, sum_k P(k | X) P(label | k), is the object's label (the rule "
              "of mhdp evaluate --reference label-posterior)")
    print("ratio = realised / predicted: near 1 where the objects follow the model; > 1 the model under-predicts "
          "what an action tells, < 1 it over-predicts")
    return 0


def cmd_demo(args):
    from .experiments import demo

    target = _json_target(args.json)
    res, text = demo(out=args.output, seed=args.seed, quick=args.quick, progress=not args.quiet,
                     log=None if args.quiet else _log)
    if target is not None:
        _emit_json(res, target)
    if target != "-":
        print(text)
    return 0


def cmd_reproduce(args):
    if getattr(args, "experiment", None) is None:
        raise InputError("say which experiment: mhdp reproduce exp1 --data DIR -o OUT, exp2 -o OUT or bundled -o OUT")
    from ._parallel import cluster

    log = None if args.quiet else _log
    ex = _execution(args)
    with cluster(**ex):  # one Ray session for all the evaluations (nothing for processes)
        return _reproduce(args, ex, log)


def _reproduce(args, ex, log):
    from . import experiments

    target = _json_target(args.json)
    common = dict(seeds=args.seeds, n_samples=args.samples, n_iter=args.iterations, progress=not args.quiet,
                  random_state=args.seed, log=log, **ex)
    if args.experiment == "exp1":
        res = experiments.exp1(args.data, args.output, sd_repeats=args.sd_repeats, **common)
    elif args.experiment == "exp2":
        res = experiments.exp2(args.output, **common)
    else:
        res = experiments.bundled(args.output, **common)
    if target is not None:
        _emit_json(res, target)
    if target != "-":  # a short summary and where the rest is (report.md holds the tables)
        out = Path(args.output).resolve()
        figures = list(res.get("figures", {}).values())
        print(experiments.summary(res))
        print(f"wrote {out / 'results.json'}, {out / 'report.md'}"
              + (f" and {len(figures)} figure{'s' if len(figures) != 1 else ''} ({', '.join(figures)})" if figures else ""))
    return 0


def cmd_report(args):
    from .data import load_dataset
    from .report import report
    from .util import check_output_folder

    check_output_folder(args.output)
    model = _load_model(args.model)
    test = None if args.testdata is None else load_dataset(args.testdata, split="test", dims=model.dims_,
                                                           layout=args.layout)
    initial = None if args.observed is None else _names(args.observed, "--observed")
    doc = report(model, args.output, test, initial=initial, obj=args.object, settings=_settings(args),
                 random_state=args.seed, progress=not args.quiet, model_name=Path(args.model).name)
    if not args.quiet:
        _log(f"wrote {doc['page']} and {len(doc['figures'])} figure{'' if len(doc['figures']) == 1 else 's'} "
             f"({', '.join(Path(p).name for p in doc['figures'].values())})")
    return 0


def cmd_serve(args):
    from .active import ActivePerception
    from .decision import DECISION_MC
    from .serve import serve

    models = [_load_model(m) for m in args.model]
    mc = dataclasses.replace(DECISION_MC, indifference=args.indifference)
    infile = sys.stdin
    if hasattr(infile, "buffer"):  # bytes that are not UTF-8 become U+FFFD: a bad request, not a dead server
        import io

        infile = io.TextIOWrapper(infile.buffer, encoding="utf-8", errors="replace")
    serve(ActivePerception(models, settings=_settings(args)), infile, sys.stdout, mc=mc)
    return 0


# ------------------------------------------------------------------ parser


class _UsageError(InputError):
    """A command line argparse refuses: shown as one ``mhdp: error:`` line like every other refusal."""


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):  # one name per option: no abbreviation stands for a longer one
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):  # argparse prints the usage and exits; one line and status 2 instead
        cmd = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        raise _UsageError(f"{cmd + ': ' if cmd else ''}{message} (see mhdp {cmd + ' ' if cmd else ''}--help)")


def _add_json(p, what="the result"):
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help=f"write {what} as JSON to FILE (to standard output when FILE is omitted or '-')")


def _add_quiet(p, what="no progress output or summary on standard error"):
    p.add_argument("-q", "--quiet", action="store_true", help=what + " (errors and warnings are still shown)")


def _add_seed(p, what="random seed (default 0)"):
    p.add_argument("--seed", type=_nonneg_int, default=0, help=what)


def _add_workers(p):
    p.add_argument("--workers", type=_pos_int, default=None, metavar="N",
                   help="run the objects on N worker processes (default 1: in this process); with --ray, N Ray tasks "
                        "at a time (default: as many as the cluster has CPUs). The results are the same bit for bit")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run on a Ray cluster (pip install 'mhdp[ray]'): the one at ADDRESS, or a local one when no "
                        "address is given (write --ray=ADDRESS before positional arguments)")
    p.add_argument("--threads", type=_pos_int, default=None, metavar="T",
                   help="numba kernel threads per worker (default: cores / workers for processes, 1 for Ray)")


def _execution(args) -> dict:
    """The keywords of --workers / --ray / --threads (evaluate, information_calibration, the reproductions)."""
    if args.ray is None:
        return {"workers": args.workers or 1, "backend": "processes", "threads": args.threads}
    return {"workers": args.workers, "backend": "ray", "ray_address": args.ray or None, "threads": args.threads}


def _add_samples(p, default):
    p.add_argument("--samples", type=_pos_int, default=default, help=f"posterior samples K (default {default})")


def _add_recognition(p, target=True):
    """The recognition settings (mhdp.active.RecognitionSettings): the same options and defaults in every command."""
    _add_samples(p, 5000)
    p.add_argument("--resamples", type=_pos_int, default=1, metavar="R",
                   help="pool R independent resamples of each observation (when the model resamples to N^m), "
                        "K/R samples each, so a decision does not hang on one resample (default 1)")
    p.add_argument("--calibrate", action=argparse.BooleanOptionalAction, default=True,
                   help="calibrated information gain: effective feature counts from the categories' overdispersion "
                        "(default); --no-calibrate is the paper's estimator")
    if target:
        _add_target(p)


def _add_cost_options(p):
    p.add_argument("--costs", default=None, help="cost (e.g. seconds) of each action: as=30,ah=30,h=40 (cost-benefit selection)")
    p.add_argument("--time-budget", type=_number("--time-budget"), default=None, help="total cost available for the actions")
    p.add_argument("--stop-gain", type=_number("--stop-gain"), default=None, help="stop when the best remaining IG is below this (nats)")
    p.add_argument("--stop-confidence", type=_number("--stop-confidence", positive=True), default=None,
                   help="stop when the top category's probability exceeds this")
    p.add_argument("--actions", default=None, help="actions yielding several modalities: shake=as+h;hit=ah (default: the model's)")


def _observed_option(p, required, nothing=False):
    p.add_argument("--observed", dest="observed", required=required, metavar="MODS",
                   help="modalities observed (comma list: v or v,h)" + ("" if required else "; default: all the object has")
                   + ("; none: nothing yet (the first action from the prior)" if nothing else ""))


def _add_layout(p):
    """--layout: every command that reads a dataset folder takes it."""
    p.add_argument("--layout", default="auto", choices=["auto", "generic", "authors", "objects"],
                   help="layout of a dataset folder (default: detected, or said by its modalities.toml; ambiguous "
                        "folders are refused)")


def _parser_fit(sub):
    f = sub.add_parser("fit", help="fit an MHDP to a dataset and save the model", description="Fit an MHDP to a dataset and save the model (.npz).")
    f.add_argument("data", help="dataset directory (generic layout, or the authors' root / training folder)")
    f.add_argument("-o", "--output", required=True, help="model file to write (.npz)")
    f.add_argument("--iterations", type=_pos_int, default=200, help="Gibbs sweeps (default 200)")
    _add_seed(f)
    f.add_argument("--representation", default="auto", choices=["auto", "dispersion", "paper"],
                   help="how histograms become the model's features (mhdp.representation): 'auto' (default: modalities "
                   "balanced by size and spread, one categorical per quantile-binned variable), 'dispersion' (only "
                   "lopsided modalities scaled: finer categories), 'paper' (the paper's model: nothing balanced, one "
                   "categorical per modality, Gibbs moves only)")
    f.add_argument("--resample", default=None, help="the paper's random resampling of the histograms to N^m features: "
                   "v=100,as=80,... or 'paper' (Experiment 1's totals)")
    f.add_argument("--weights", default=None, help="modality weights w^m: v=1,h=2")
    f.add_argument("--alpha0", default=None, help="Dirichlet alpha0: one number or v=2,h=1 (default: modalities.toml, "
                   "else 2)")
    f.add_argument("--temper", default="none", help="after the fit, likelihood temperatures for recognition and the "
                   "information gain (MHDP.temper): 'none' (default), 'labels' (chosen by the training labels' "
                   "leave-one-out score; needs labels.csv), one temperature in (0, 1] for all, or v=0.5,h=0.3")
    f.add_argument("--split-merge", type=_nonneg_int, default=None,
                   help="split-merge proposals on the categories per sweep (default: MHDP's, see mhdp.MHDP; 0: Gibbs "
                   "moves only, as the paper)")
    f.add_argument("--lam", type=_number("--lam", positive=True, maximum=1e6), default=0.1, help="table concentration lambda (default 0.1)")
    f.add_argument("--gamma", type=_number("--gamma", positive=True, maximum=1e6), default=1.0, help="category concentration gamma (default 1)")
    f.add_argument("--resample-hyper", action="store_true", help="resample lambda and gamma during sampling")
    f.add_argument("--chains", type=_pos_int, default=1, help="independent training chains, run in threads on the cores; "
                   "the best by log joint is kept and their agreement (ARI) reported (default 1)")
    f.add_argument("--ensemble", type=_pos_int, default=1, metavar="C",
                   help="fit C models with seeds derived from --seed (mhdp.ensemble.fit_ensemble; the first is --seed's "
                   "own model) and write them to OUTPUT, OUTPUT-1, ..., OUTPUT-(C-1): decisions averaged over them "
                   "(mhdp serve, plan --ensemble) do not hang on one training state (default 1)")
    f.add_argument("--split", default=None, choices=["training", "test"], help="part of the authors' layout to read (default training)")
    f.add_argument("--layout", default="auto", choices=["auto", "generic", "authors", "objects"],
                   help="data layout (default: detected; ambiguous folders are refused)")
    _add_json(f, "what was fitted (the files, and mhdp info's description of each model)")
    _add_quiet(f)
    f.set_defaults(func=cmd_fit)


def _parser_recognize_info(sub):
    r = sub.add_parser("recognize", help="category posterior of new objects", description="Category posterior of new objects.")
    r.add_argument("model", help="model file (.npz) written by mhdp fit")
    r.add_argument("objects", nargs="+", metavar="OBJECT",
                   help="files <name>_<modality>.csv, folders of <modality>.csv, or a folder of several objects")
    _observed_option(r, False)
    _add_layout(r)
    _add_recognition(r, target=False)
    _add_seed(r)
    _add_json(r)
    _add_quiet(r, "no notes on standard error")
    r.set_defaults(func=cmd_recognize)
    i = sub.add_parser("info", help="describe a model file", description="Describe a model file.")
    i.add_argument("model", help="model file (.npz)")
    _add_json(i)
    i.set_defaults(func=cmd_info)


def _add_indifference(p):
    p.add_argument("--indifference", type=_number("--indifference", maximum=0.99), default=0.0, metavar="F",
                   help="actions whose gain falls short of the best by less than this share of it are a tie, broken "
                        "by cost, then action order (default 0; 0.05 is STABLE_MC)")


def _add_target(p):
    p.add_argument("--target", default="category", choices=("category", "labels"),
                   help="what the information gain is about: the category (the paper; default) or the label, with "
                        "P(label | category) from the model's training labels (labels.csv)")


def _add_ensemble(p, what):
    p.add_argument("--ensemble", default=None, metavar="MODELS",
                   help="comma list of further model files (fitted on the same data with other seeds): " + what)


def _parser_plan_evaluate(sub):
    from ._validation import EVAL_METHODS, REFERENCES

    OPTIMIZERS = ("greedy", "lazy", "random")  # mhdp.selection.OPTIMIZERS, without importing the library for --help

    p = sub.add_parser("plan", help="the next action(s) by information gain, from the observed modalities",
                       description="The next action(s) by information gain, from the observed modalities only.")
    p.add_argument("model", help="model file (.npz)")
    p.add_argument("objects", nargs="+", metavar="OBJECT", help="histogram files <name>_<modality>.csv or a folder (one object)")
    _observed_option(p, True, nothing=True)
    _add_layout(p)
    p.add_argument("--budget", type=_pos_int, default=1, help="number of actions to plan (default 1)")
    p.add_argument("--method", default="lazy", choices=sorted(OPTIMIZERS), help="optimizer (default lazy)")
    _add_recognition(p)
    _add_indifference(p)
    _add_ensemble(p, "actions planned by the information gain averaged over all the models")
    _add_seed(p)
    _add_cost_options(p)
    _add_json(p)
    _add_quiet(p, "no notes on standard error")
    p.set_defaults(func=cmd_plan)

    e = sub.add_parser("evaluate", help="the simulated active-perception protocol on a test set",
                       description="The simulated active-perception protocol of the paper on a test set.")
    e.add_argument("model", help="model file (.npz)")
    e.add_argument("testdata", help="test dataset directory (e.g. the authors' test/ folder)")
    _observed_option(e, True, nothing=True)
    _add_layout(e)
    e.add_argument("--methods", default="greedy,lazy,random", help=f"comma list of {','.join(EVAL_METHODS)} (default greedy,lazy,random)")
    _add_recognition(e)
    _add_indifference(e)
    _add_ensemble(e, "greedy and lazy decide by the information gain averaged over all the models; the scores "
                     "(KL, accuracy, best/worst/average) are the first model's, label-posterior accuracy the "
                     "averaged label posterior's")
    e.add_argument("--seeds", type=_pos_int, default=1, help="repeat the protocol with this many seeds (default 1)")
    _add_seed(e)
    e.add_argument("--reference", default="auto", choices=REFERENCES,
                   help="what counts as correct: labels (test label -> category holding most training objects of it), "
                        "twins (training object of the same id), auto (labels when both sides have them, else twins), "
                        "label-posterior (the most probable label, sum_k P(k|X) P(label|k), is the object's label)")
    _add_cost_options(e)
    e.add_argument("--adaptive-mc", type=_number("--adaptive-mc", positive=True), default=None, metavar="SE",
                   help="adaptive Monte Carlo: refine each IG only to this standard error (nats) or until its comparison is settled")
    _add_workers(e)
    _add_json(e)
    _add_quiet(e, "no progress output")
    e.set_defaults(func=cmd_evaluate)

    c = sub.add_parser("calibration", help="predicted information gain against what each action really told, on a "
                       "held-out test set", description="Each action's predicted information gain beside the information "
                       "it really gave (KL of the posterior after it from the posterior before), on held-out objects, "
                       "with label accuracy when both sides have labels (mhdp.diagnostics.information_calibration).")
    c.add_argument("model", help="model file (.npz)")
    c.add_argument("testdata", help="held-out test dataset directory")
    _observed_option(c, True)
    _add_layout(c)
    _add_recognition(c)
    _add_seed(c)
    _add_workers(c)
    _add_json(c)
    _add_quiet(c, "no progress output")
    c.set_defaults(func=cmd_calibration)


def _parser_reproduce(sub):
    r = sub.add_parser("reproduce", help="reproduce the paper's experiments (tables, figures, report)",
                       description="Reproduce the paper's experiments: results.json, report.md and figures in --output.")
    rs = r.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    specs = [("exp1", "Experiment 1: the real robot data of 17 objects (vision first)", 5, 5000),
             ("exp2", "Experiment 2: synthetic data, 63 objects, 20 modalities (modality 1 first)", 1, 5000),
             ("bundled", "beyond the paper: actions that yield two modalities (joint IG vs separate)", 3, 2000)]
    for name, helptext, seeds, samples in specs:
        e = rs.add_parser(name, help=helptext, description=helptext)
        if name == "exp1":
            e.add_argument("--data", required=True, help="the authors' data folder (holding training/ and test/)")
            e.add_argument("--sd-repeats", type=_number("--sd-repeats", integer=True, positive=True), default=100,
                           help="repeats per K for figure 12 (default 100, at least 2)")
        e.add_argument("-o", "--output", required=True, help="output folder (created if needed)")
        e.add_argument("--seeds", type=_pos_int, default=seeds, help=f"model (and data) seeds (default {seeds})")
        _add_samples(e, samples)
        e.add_argument("--iterations", type=_pos_int, default=200, help="Gibbs sweeps (default 200)")
        _add_seed(e, "first seed (default 0)")
        _add_workers(e)
        _add_json(e, "results.json's content")
        _add_quiet(e, "no progress output")
    r.set_defaults(func=cmd_reproduce)


def _parser_report(sub):
    r = sub.add_parser("report", help="figures of a model (and of a test set) in one Markdown page",
                       description="PNG figures of a model and one Markdown page, DIR/report.md, linking them: its "
                                   "categories against the training labels (when it has labels) and, with a test set, "
                                   "the information gain of each action for one test object, the calibration of the "
                                   "predicted gain against what each action told, and the KL curves of greedy and "
                                   "random selection. The folder is written whole or not at all.")
    r.add_argument("model", help="model file (.npz)")
    r.add_argument("testdata", nargs="?", default=None, help="held-out test dataset directory (optional)")
    r.add_argument("-o", "--output", required=True, help="folder to create (must not exist, or be empty)")
    r.add_argument("--observed", default=None, metavar="MODS",
                   help="modalities observed first (comma list: v or v,h; default: the model's first modality)")
    r.add_argument("--object", default=None, metavar="ID",
                   help="the test object whose information gain is drawn (default: the first with the observed modalities)")
    _add_samples(r, 1000)
    r.add_argument("--calibrate", action=argparse.BooleanOptionalAction, default=True,
                   help="calibrated information gain (default); --no-calibrate is the paper's estimator")
    _add_seed(r)
    _add_layout(r)
    _add_quiet(r, "no progress output or summary")
    r.set_defaults(func=cmd_report, resamples=1)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mhdp", description="Multimodal Hierarchical Dirichlet Process: categorisation, "
                                "recognition and active perception.")
    p.add_argument("--version", action="version", version=f"mhdp {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    _parser_fit(sub)
    _parser_recognize_info(sub)
    _parser_plan_evaluate(sub)
    _parser_reproduce(sub)
    _parser_bof(sub)
    _parser_report(sub)
    d = sub.add_parser("demo", help="a short Experiment 2 on built-in synthetic data (no data needed)",
                       description="A short Experiment 2 on built-in synthetic data, with figures.")
    d.add_argument("-o", "--output", default="mhdp-demo", help="folder for figures and results (default ./mhdp-demo)")
    _add_seed(d)
    d.add_argument("--quick", action="store_true", help="an even shorter run (7 objects)")
    _add_json(d, "results.json's content")
    _add_quiet(d, "no progress output")
    d.set_defaults(func=cmd_demo)
    s = sub.add_parser("serve", help="active-perception sessions over JSON lines on stdin/stdout",
                       description="Active-perception sessions for a controller in any language: JSON lines on standard "
                                   "input, one answer per request on standard output (see the README).")
    s.add_argument("model", nargs="+", metavar="MODEL",
                   help="model file (.npz); several (fitted on the same data with different --seed): an ensemble, "
                        "actions ranked by the information gain averaged over them")
    _add_recognition(s)
    _add_indifference(s)
    s.set_defaults(func=cmd_serve)
    return p


def _words_arg(text, flag="--words", example="v=25,h=5"):
    """--words / --quantile: one number for every modality, or per modality (v=25,h=5)."""
    if text is None:
        return None
    t = text.strip()
    if t.isdigit():
        return int(t)
    return _kv_list(text, int, flag, example=example) or None


def _toml_key(name: str) -> str:
    """A modality name as a TOML key (a basic string; names hold no control characters)."""
    return json.dumps(name, ensure_ascii=False)


def cmd_bof_fit(args):
    from .bof import FeatureEncoder
    from .rawdata import read_feature_folder
    from .util import check_output_file

    check_output_file(args.output)
    words = _words_arg(args.words)
    quantile = _words_arg(args.quantile, "--quantile", "q=8")
    if isinstance(words, int) and isinstance(quantile, int):
        raise InputError("--words and --quantile are both one number for every modality: give one of them per "
                         "modality (e.g. --words v=25 --quantile 4)")
    both = sorted(set(words) & set(quantile)) if isinstance(words, dict) and isinstance(quantile, dict) else []
    if both:
        raise InputError(f"modality {_safe(both[0])!r} is given both words and quantile bins (--words, --quantile)")
    if args.model is not None:
        check_output_file(args.model)
    tables, ids, labels = read_feature_folder(args.raw, single_row=tuple(quantile or ()) if isinstance(quantile, dict)
                                              else ())
    enc = FeatureEncoder(words=words, quantile=quantile, random_state=args.seed).fit(tables, ids)
    if args.model is None:
        enc.save(args.output)
    else:  # raw features to a model in one step: the training objects encoded in memory, encoder and model one set
        from .data import Dataset
        from .model import MHDP
        from .util import collect_writes, write_files_atomically

        counts, settings = _encoded(enc, tables, ids)
        ds = Dataset(enc.modalities_, counts, ids, labels, settings, source=str(args.raw))
        model = MHDP(n_iter=args.iterations, random_state=args.seed).fit(ds, progress=not args.quiet)
        with collect_writes() as files:
            enc.save(args.output)
            model.save(args.model)
        write_files_atomically(files)
    if not args.quiet:
        parts = []
        for m in enc.modalities_:
            if enc.kinds_[m] == "codebook":
                parts.append(f"{_safe(m)}: {enc.bof_.codebooks_[m].cluster_centers_.shape[0]} words over "
                             f"{enc.dims_[m]}-d vectors")
            else:
                parts.append(f"{_safe(m)}: {enc.dims_[m]} measurements in {enc.quantile_[m].n_bins} quantile bins")
        _log(f"fitted on {len(ids)} objects ({'; '.join(parts)}); wrote {args.output}")
        if args.model is not None:
            _log(f"fitted the MHDP on them: {model.n_categories_} categories; wrote {args.model} (mhdp info, "
                 f"recognize and plan read it; new objects: mhdp bof transform {args.output} RAW -o FOLDER)")
    return 0


def _encoded(enc, tables, ids) -> tuple:
    """The objects' counts through a fitted encoder, and the per-modality settings a dataset of them carries
    (each quantile modality's measurements, one categorical each in the model)."""
    counts = enc.transform(tables, ids)
    settings = {m: {"variables": enc.dims_[m]} for m in enc.modalities_ if enc.kinds_[m] == "quantile"}
    return counts, settings


def cmd_bof_transform(args):
    from .bof import FeatureEncoder
    from .util import write_folder_atomically
    from .rawdata import read_feature_folder

    enc = FeatureEncoder.load(args.encoder)
    tables, ids, labels = read_feature_folder(args.raw, modalities=enc.modalities_,
                                              single_row=tuple(m for m in enc.modalities_ if enc.kinds_[m] == "quantile"))
    counts, settings = _encoded(enc, tables, ids)
    files = {f"{m}.csv": "".join(",".join(map(str, row)) + "\n" for row in counts[m].tolist()) for m in counts}
    files["objects.txt"] = "".join(f"{o}\n" for o in ids)
    # the layout, said by the folder itself (a modality such as slow_audio.csv also fits <object>_<modality>.csv),
    # and each quantile modality's measurements (one categorical each in the model)
    toml = ['layout = "generic"  # written by mhdp bof transform\n']
    for m, st in settings.items():
        toml.append(f"\n[{_toml_key(m)}]\nvariables = {st['variables']}  # measurements, in "
                    f"{enc.quantile_[m].n_bins} quantile bins each\n")
    files["modalities.toml"] = "".join(toml)
    if labels is not None:
        files["labels.csv"] = "".join(f"{v}\n" for v in labels.tolist())
    write_folder_atomically(args.output, files)
    if not args.quiet:
        unseen = {m: int((c.sum(axis=1) == 0).sum()) for m, c in counts.items()}
        note = "; not observed: " + ", ".join(f"{_safe(m)} {n}" for m, n in unseen.items() if n) if any(unseen.values()) else ""
        _log(f"encoded {len(ids)} objects into {args.output} (a dataset folder for mhdp fit / recognize){note}")
    return 0


def _parser_bof(sub):
    b = sub.add_parser("bof", help="raw feature vectors to histograms (k-means codebooks, quantile bins)",
                       description="Raw feature tables to the histograms the MHDP reads. A raw folder holds one "
                                   "<modality>.csv per modality with one row 'object_id, x1, ..., xD' per feature "
                                   "vector (any number per object), optional objects.txt (the objects, in order) and "
                                   "labels.csv (rows 'object_id, label').")
    bs = b.add_subparsers(dest="bof_command", metavar="STEP")
    f = bs.add_parser("fit", help="fit the encoders on training objects", description="Fit one k-means codebook per "
                      "modality (or quantile bins for --quantile ones) on the training objects' raw features.")
    f.add_argument("raw", help="raw feature folder of the training objects")
    f.add_argument("-o", "--output", required=True, help="encoder file to write (.npz)")
    f.add_argument("--words", default=None, help="codebook size: one number for every modality not in --quantile, "
                   "or v=25,h=5 (default 25, the paper's for vision and sound)")
    f.add_argument("--quantile", default=None, help="modalities of measurements (one row per object) and their bins "
                   "per measurement: q=8, or one number for every modality not in --words (a codebook fitted on "
                   "one row per object is warned about)")
    f.add_argument("--model", default=None, metavar="MODEL",
                   help="also fit the MHDP (its defaults) on the encoded training objects and write it to MODEL: raw "
                   "features to a model in one step, encoder and model written as a set (for other fit settings: "
                   "mhdp bof transform, then mhdp fit)")
    f.add_argument("--iterations", type=_pos_int, default=200, help="Gibbs sweeps of the --model fit (default 200)")
    _add_seed(f)
    f.add_argument("-q", "--quiet", action="store_true", help="no summary")
    f.set_defaults(func=cmd_bof_fit)
    t = bs.add_parser("transform", help="encode objects into a dataset folder",
                      description="Encode the raw features of objects (training or new ones) into a dataset folder "
                                  "(generic layout: <modality>.csv counts, objects.txt, labels.csv, and "
                                  "modalities.toml saying the layout and each quantile modality's measurements), "
                                  "written whole or not at all.")
    t.add_argument("encoder", help="encoder file from mhdp bof fit")
    t.add_argument("raw", help="raw feature folder")
    t.add_argument("-o", "--output", required=True, help="dataset folder to create (must not exist, or be empty)")
    t.add_argument("-q", "--quiet", action="store_true", help="no summary")
    t.set_defaults(func=cmd_bof_transform)
    b.set_defaults(func=lambda args: (b.print_help(sys.stderr), 2)[1])


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings for the user (missing modalities, ...) as one line each, when they happen; others are dropped."""
    if issubclass(category, UserWarning):
        print(f"mhdp: warning: {_safe(message)}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except _UsageError as exc:
        print(f"mhdp: error: {_safe(exc)}", file=sys.stderr)
        return 2
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = _show_warning
            return int(args.func(args) or 0)
    except InputError as exc:
        print(f"mhdp: error: {_safe(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            return 0
        print(f"mhdp: error: {_safe(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mhdp: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        par = sys.modules.get("mhdp._parallel")  # workers that keep dying, a Ray cluster that fails
        if par is None or not isinstance(exc, par.ExecutionError):
            raise
        print(f"mhdp: error: {_safe(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
