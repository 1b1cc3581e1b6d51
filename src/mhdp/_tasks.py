"""The protocol's tasks: one object for one seed, every method on it (:func:`mhdp.protocol.evaluate`).

What the parent process (:mod:`mhdp.protocol`, :mod:`mhdp.diagnostics`) and the workers (:mod:`mhdp._parallel`)
share: the :class:`Setup` of a run (one :class:`~mhdp.active.ActivePerception` per model, the methods and options),
:func:`make_setup` that checks and builds it, :func:`run_task` / :func:`object_runs` that run every method
on one object (paired: the methods share its recognitions), and :func:`calibration_task` /
:func:`calibration_object`, one object of :func:`mhdp.diagnostics.information_calibration`. They import this
module; it imports none of them.
"""

from __future__ import annotations

import dataclasses
import itertools
import time

import numpy as np

from . import selection as _sel
from ._validation import EVAL_METHODS, remaining_actions
from .active import ActivePerception, kl_divergence
from .errors import InputError
from .labels import LabelTable, mean_label_posterior
from .session import Session

__all__ = ["ADAPTIVE_METHODS", "Run", "Setup", "calibration_object", "calibration_task", "make_setup", "object_runs",
           "run_task"]

ADAPTIVE_METHODS = ("greedy", "lazy", "random")


@dataclasses.dataclass
class Run:
    """One method on one object for one seed: per step KL, correctness and cost spent."""

    kl: np.ndarray
    acc: np.ndarray
    spent: np.ndarray
    sequence: list | None
    n_evaluations: int = 0
    samples: int = 0
    gains: list | None = None
    posteriors: list | None = None
    ties: dict | None = None


@dataclasses.dataclass
class Setup:
    """What every object's runs share: the perceiver (its first model scores), the methods and options."""

    ap: ActivePerception
    initial: tuple
    methods: tuple
    cand: list
    options: dict


def object_caches(ap: ActivePerception, full_obs: dict, object_seed: int) -> list:
    """The object's recognition caches, one per model, seeded as a :class:`~mhdp.session.Session` of ``object_seed`` seeds its own."""
    caches = ap.caches(object_seed)
    for c in caches:
        c.add(full_obs)
    return caches


def object_runs(setup: Setup, full_obs: dict, ref_j: int, object_seed: int, keep_details: bool) -> dict:
    """Every method on one object (paired: they share its recognitions, one cache per model)."""
    ap = setup.ap
    caches = object_caches(ap, full_obs, object_seed)
    cache = caches[0]
    present = set(cache.observed)
    lacking = [m for m in setup.initial if m not in present]
    if lacking:
        raise InputError(f"the object has no {lacking[0]!r} histogram to start from")
    cand = [a for a in setup.cand if set(ap.actions[a]) <= present]  # actions this object can reveal
    n_steps = len(setup.cand)
    p_full = cache(frozenset(present)).posterior
    init = frozenset(setup.initial)

    def state(taken) -> frozenset:
        return init | frozenset(m for a in taken for m in ap.actions[a])

    tables = setup.options.get("label_tables")
    if tables is not None:
        tables = [LabelTable(np.asarray(t["labels"], dtype=np.int64), np.asarray(t["prob"], dtype=np.float64)) for t in tables]

    def score(mods):
        rec = cache(mods)
        if tables is None:
            guess = np.argmax(rec.posterior)
        else:  # the ensemble's label posterior (labels are shared by the models)
            guess = np.argmax(mean_label_posterior(tables, [rec] + [k(mods) for k in caches[1:]]))
        return kl_divergence(p_full, rec.posterior), float(guess == ref_j)

    def curves(path, costs):
        """KL, correctness and cost after each step of ``path`` (held after the last action)."""
        kl, acc, spent = np.empty(n_steps + 1), np.empty(n_steps + 1), np.empty(n_steps + 1)
        total = 0.0
        for step in range(n_steps + 1):
            if 0 < step <= len(path):
                total += costs[path[step - 1]] if costs else 1.0
            kl[step], acc[step] = score(state(path[:step]))
            spent[step] = total
        return kl, acc, spent

    out = {}
    for meth in setup.methods:
        if meth in ADAPTIVE_METHODS:
            out[meth] = adaptive_run(setup, meth, caches, cand, object_seed, curves, keep_details)
            if keep_details:
                seq = out[meth].sequence
                out[meth].posteriors = [cache(state(seq[:step])).posterior.tolist() for step in range(n_steps + 1)]
        else:
            out[meth] = exhaustive_run(meth, cand, n_steps, lambda A: score(state(A)))
    return {"runs": out, "full": p_full}


def adaptive_run(setup, meth, caches, cand, object_seed, curves, keep_details) -> Run:
    opt = setup.options
    s = Session(setup.ap, list(setup.initial), method=meth, actions={a: setup.ap.actions[a] for a in cand},
                costs=opt["costs"], stop=opt["stop"], mc=opt["mc"], combine=opt["combine"],
                random_state=object_seed, cache=caches)
    while True:
        sug = s.suggest()
        if sug.action is None:
            break
        s.observe(sug.action)
    res = s.result()
    seq = list(res.sequence)
    kl, acc, spent = curves(seq, opt["costs"])
    run = Run(kl, acc, spent, seq, res.n_evaluations, int(sum(s._objective.samples_used)),
               ties={int(k): list(v) for k, v in res.ties.items()})
    if keep_details:
        run.gains = [{a: float(v) for a, v in g.items()} for g in res.gains]
    return run


def exhaustive_run(meth, cand, n_steps, score) -> Run:
    """best / worst: the set of each size with the lowest / highest KL; average: the mean over all sets of each size."""
    kl_of = {}

    def kl_only(A):
        key = frozenset(A)
        if key not in kl_of:
            kl_of[key] = score(A)
        return kl_of[key][0]

    bf = _sel.brute_force(kl_only, cand)
    pad = n_steps + 1 - len(bf.best)  # actions this object cannot reveal: its state stays the final one
    if meth == "average":
        kl = np.array(bf.average + [bf.average[-1]] * pad)
        acc = [np.mean([kl_of[frozenset(c)][1] for c in itertools.combinations(cand, L)]) for L in range(len(cand) + 1)]
        seq = None
    else:
        sets = bf.best_sets if meth == "best" else bf.worst_sets
        kl = np.array((bf.best if meth == "best" else bf.worst) + [bf.best[-1]] * pad)
        acc = [kl_of[A][1] for A in sets]
        seq = [sorted(A) for A in sets]
    acc = np.array(acc + [acc[-1]] * pad)
    return Run(kl, acc, np.arange(n_steps + 1, dtype=float), seq, 0, 0)


def check_methods(methods) -> tuple:
    methods = tuple(methods)
    if not methods:
        raise InputError(f"name at least one method: {', '.join(EVAL_METHODS)}")
    for m in methods:
        if m not in EVAL_METHODS:
            raise InputError(f"unknown method {m!r}; choose from {', '.join(EVAL_METHODS)}")
    if len(set(methods)) != len(methods):
        raise InputError(f"a method is named twice: {list(methods)}")
    return methods


def make_setup(ap: ActivePerception, test, initial, methods, options) -> Setup:
    """The run's :class:`Setup`, checked against the test data (``ap``'s models are checked alike by check_ensemble)."""
    model = ap.model
    model._check_fitted()
    methods = check_methods(methods)
    initial = tuple(initial)  # () : every object starts from nothing observed (the first action from the prior)
    for m in initial:
        if m not in model.modalities_:
            raise InputError(f"unknown initial modality {m!r}; the model has {list(model.modalities_)}")
    unknown = [m for m in test.modalities if m not in model.modalities_]
    if unknown:
        raise InputError(f"the test data has modality {unknown[0]!r}, which the model does not know ({list(model.modalities_)})")
    wrong = [m for m in test.modalities if test.dims[m] != model.dims_[m]]
    if wrong:
        raise InputError(f"the test data's modality {wrong[0]!r} has {test.dims[wrong[0]]} bins, the model {model.dims_[wrong[0]]}")
    cand = remaining_actions(ap.actions, initial)
    if not cand:
        raise InputError(f"nothing to choose: the initial modalities {list(initial)} are all that the actions yield")
    if any(m in ("best", "worst", "average") for m in methods) and len(cand) > 12:
        raise InputError(f"best/worst/average enumerate all 2^{len(cand)} sets of actions: too many; leave them out")
    costs = options["costs"]
    if costs is not None:
        unknown = [a for a in costs if a not in ap.actions]
        if unknown:
            raise InputError(f"costs name unknown action {unknown[0]!r}; the actions are {list(ap.actions)}")
        missing = [a for a in cand if a not in costs]
        if missing:
            raise InputError(f"no cost given for action {missing[0]!r}")
    return Setup(ap, initial, methods, cand, options)


def run_task(setup, counts: dict, task: tuple) -> dict:
    """One task ``(index, row, reference, object seed, keep details)`` on a setup: plain results.

    ``counts[m][row]`` are the object's counts in modality ``m``. Returns
    ``{"index", "runs": {method: dict of a Run's fields}, "full": posterior, "seconds"}``,
    or ``{"index", "row", "error": message}`` for bad input (the parent names the object).
    """
    index, row, ref_j, seed, keep = task
    obs = {m: c[row].copy() for m, c in counts.items()}
    t0 = time.perf_counter()
    try:
        res = object_runs(setup, obs, ref_j, seed, keep)
    except InputError as exc:
        return {"index": index, "row": row, "error": str(exc)}
    return {"index": index, "runs": {m: dataclasses.asdict(r) for m, r in res["runs"].items()}, "full": res["full"],
            "seconds": time.perf_counter() - t0}


def calibration_object(member, initial, cand, full_obs: dict, label: int, seed: int, table) -> dict | None:
    """One object of :func:`~mhdp.diagnostics.information_calibration`; None when it lacks an initial modality.

    ``member`` is the model's :class:`~mhdp.active.ModelPerception`, ``table``
    its :class:`~mhdp.labels.LabelTable` (None without labels and
    ``target="categories"``), ``label`` the object's label (-1: none). The
    recognitions come from one cache seeded ``seed``; action ``i`` of ``cand``
    has its gain estimated with ``default_rng([seed, i])``. Returns
    ``{"before": correct before any action or None, "actions": {action: [predicted, realised, correct after or
    None]}}`` for the actions whose modalities the object has, in ``cand`` order.
    """
    if not all(m in full_obs for m in initial):
        return None
    target = member.target
    cache = member.cache(seed)
    cache.add(full_obs)
    init = frozenset(initial)
    r0 = cache(init)
    before = float(table.predict(r0) == label) if label >= 0 else None
    acts = {}
    for i, a in enumerate(cand):
        mods = frozenset(member.actions[a])
        if not mods <= set(cache.observed):
            continue
        g = member.set_gain(r0, [a], random_state=np.random.default_rng([seed, i])).value
        r1 = cache(init | mods)
        if target == "labels":
            k = kl_divergence(table.posterior(r1), table.posterior(r0))
        else:
            k = kl_divergence(r1.posterior, r0.posterior)
        acts[a] = [g, k, float(table.predict(r1) == label) if label >= 0 else None]
    return {"before": before, "actions": acts}


def calibration_task(setup, counts: dict, task: tuple) -> dict:
    """One task ``(index, row, label, object seed)`` of information_calibration on a setup: plain results.

    ``setup.options["label_table"]`` is the label table as plain data (or
    None). Returns ``{"index", "object": calibration_object's result, "seconds"}``,
    or ``{"index", "row", "error": message}`` for bad input.
    """
    index, row, label, seed = task
    obs = {m: c[row].copy() for m, c in counts.items()}
    t = setup.options.get("label_table")
    table = None if t is None else LabelTable(np.asarray(t["labels"], dtype=np.int64), np.asarray(t["prob"], dtype=np.float64))
    t0 = time.perf_counter()
    try:
        res = calibration_object(setup.ap.members[0], setup.initial, setup.cand, obs, label, seed, table)
    except InputError as exc:
        return {"index": index, "row": row, "error": str(exc)}
    return {"index": index, "object": res, "seconds": time.perf_counter() - t0}
