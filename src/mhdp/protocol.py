"""The simulated active-perception protocol of sections 5 and 6 of the paper.

For every test object: start from the ``initial`` modalities, reveal the
modalities of each action as each method chooses it, and record after every
step the KL divergence KL(P(k | X^M) || P(k | X^observed)) to the
full-information posterior, whether the argmax category matches the
reference, and the number of IG evaluations. The adaptive methods (greedy,
lazy greedy, random) run as :class:`mhdp.session.Session` objects, so a
robot's session with the same seed makes the same choices; the exhaustive
baselines (best, worst, average over all orders) score every set. ``model``
may be an ensemble (a sequence of models): greedy and lazy then decide by the
gain averaged over the models, as ``Session(models, ...)`` does, and the
scores stay the first model's.

:func:`evaluate` returns an :class:`EvaluationResult` (``to_json()``,
``to_text()``); with ``workers=N`` or ``backend="ray"`` its tasks (one object
for one seed, every method) run on worker processes or a Ray cluster
(:mod:`mhdp._parallel`) with the same result bit for bit; :func:`stopping_analysis` replays stopping rules on greedy's
runs; :func:`compare_adaptive_mc` compares adaptive Monte Carlo with fixed K
decision by decision; :func:`information_calibration` sets each action's
predicted information gain beside what it really told on held-out objects;
:func:`reference_categories` says which category counts as correct for each
test object.
"""

from __future__ import annotations

import dataclasses
import itertools
import time as _time
from typing import Sequence

import numpy as np

from . import _parallel as _par
from . import selection as _sel
from ._validation import EVAL_METHODS, REFERENCES, check_int, check_random_state, normalize_actions, remaining_actions, spawn_seed
from .active import DECISION_MC, ActivePerception, AdaptiveMC, kl_divergence
from .ensemble import EnsembleObjective, as_models, ensemble_seeds
from .errors import InputError
from .labels import LabelTable, check_label_tables, label_table, mean_label_posterior
from .objectives import AdaptiveObjective
from .session import Session

__all__ = [
    "EVAL_METHODS",
    "REFERENCES",
    "EvaluationResult",
    "MethodResult",
    "evaluate",
    "reference_categories",
    "stopping_analysis",
    "compare_adaptive_mc",
    "information_calibration",
]

ADAPTIVE_METHODS = ("greedy", "lazy", "random")


# ---------------------------------------------------------------------------
# Reference categories
# ---------------------------------------------------------------------------


def reference_categories(model, test, reference="auto", *, train_labels=None) -> tuple[np.ndarray, str]:
    """The category that counts as correct for each test object, and how it was found.

    Parameters
    ----------
    model : MHDP
    test : Dataset
    reference : {"auto", "labels", "twins", "label-posterior"} or array of int
        ``"labels"``: each test object's label is mapped to the category
        holding most training objects of that label (a label no training
        object has maps to the not-yet-seen category, index C; an object
        without a label, -1, is never counted correct). Needs labels on both
        sides (``model.training_labels_`` and ``test.labels``).
        ``"twins"``: the training object with the same id (never by position).
        ``"auto"``: labels when both sides have them, else twins when every
        test id is a training id, else an error. An array gives the
        categories directly. ``"label-posterior"`` (labels on both sides)
        does not map labels to categories: an object counts as recognised
        when its most probable label, ``argmax_l sum_k P(k | X) P(l | k)``
        with ``P(l | k)`` from :func:`mhdp.labels.label_table`, is its
        label; the returned array then holds each test label's index in
        ``label_table(model).labels`` (-1: no training object has it, or no
        label). Unlike ``"labels"`` it does not count a label spread over
        several categories as wrong everywhere but in its largest one.
    train_labels : array of int, optional
        The training objects' labels, in place of ``model.training_labels_``.

    Returns
    -------
    (ndarray of shape (n_test,), str)
        The categories and the name of the rule used.
    """
    if reference is not None and not isinstance(reference, str):
        ref = np.asarray(reference)
        C = model.n_categories_
        if ref.shape != (test.n_objects,) or not np.issubdtype(ref.dtype, np.integer) or (ref.size and (ref.min() < -1 or ref.max() > C)):
            raise InputError(f"reference must hold one category in 0..{C} (or -1) per test object ({test.n_objects})")
        return ref.astype(np.int64), "given"
    if reference not in REFERENCES:
        raise InputError(f"reference must be one of {', '.join(REFERENCES)}, got {reference!r}")
    if train_labels is None:
        train_labels = getattr(model, "training_labels_", None)
    elif np.shape(train_labels) != (len(model.object_ids_),) or not np.issubdtype(np.asarray(train_labels).dtype, np.integer):
        raise InputError(f"train_labels must hold one integer label per training object ({len(model.object_ids_)})")
    has_labels = train_labels is not None and test.labels is not None
    ids = list(model.object_ids_)
    if reference in ("labels", "label-posterior") or (reference == "auto" and has_labels):
        if not has_labels:
            side = "the model's training data" if train_labels is None else "the test data"
            raise InputError(f"reference {reference!r} needs labels on both sides, and {side} has none (labels.csv)")
        if reference == "label-posterior":
            values = label_table(model, np.asarray(train_labels)).labels
            pos = {int(v): i for i, v in enumerate(values)}
            return np.array([pos.get(int(lab), -1) for lab in test.labels], dtype=np.int64), "label-posterior"
        return _label_categories(model, np.asarray(train_labels), test.labels), "labels"
    missing = [o for o in test.object_ids if o not in ids]
    if not missing:
        pos = {o: i for i, o in enumerate(ids)}
        return np.array([model.training_argmax_[pos[o]] for o in test.object_ids], dtype=np.int64), "twins"
    if reference == "twins":
        raise InputError(f"reference 'twins': test object {missing[0]!r} has no training object of that id "
                         f"({len(missing)} of {test.n_objects} have none)")
    raise InputError("no reference categories: the test objects have no labels matching training labels and their ids "
                     f"are not training ids (e.g. {missing[0]!r}); give labels on both sides or test ids that name training objects")


def _label_categories(model, train_labels: np.ndarray, test_labels: np.ndarray) -> np.ndarray:
    C = model.n_categories_
    am = model.training_argmax_
    out = np.full(test_labels.shape[0], -1, dtype=np.int64)
    for lab in np.unique(test_labels):
        if lab < 0:
            continue
        members = am[train_labels == lab]
        out[test_labels == lab] = np.bincount(members, minlength=C).argmax() if members.size else C
    return out


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class MethodResult:
    """What one method did over the test objects (means over seeds and objects unless said otherwise).

    ``kl`` and ``accuracy`` are per step (step 0 = the initial modalities);
    ``kl_per_object`` / ``accuracy_per_object`` are (objects x steps) means
    over seeds; ``sequences`` are the first seed's actions per object (for
    best / worst the sets of each size; None for average); ``gains`` and
    ``posteriors`` the first seed's IG values seen and posteriors per step;
    ``ig_evaluations`` has ``mean``, ``sd`` and ``per_object``; with costs,
    ``time`` (mean cost spent per step) and ``vs_time``; for greedy,
    ``stopping`` (see :func:`stopping_analysis`). For greedy and lazy,
    ``ties`` holds the first seed's steps per object where the tie rule of
    ``mc`` chose (step index -> the tied actions; see
    :class:`mhdp.active.AdaptiveMC`) and ``tie_rule_share`` the share of all
    actions taken (every seed and object) that the tie rule chose.
    """

    kl: list
    kl_sd_over_seeds: list | None
    kl_per_object: list
    accuracy: list
    accuracy_per_object: list
    recognized_per_step: list
    sequences: list
    gains: list
    posteriors: list
    ig_evaluations: dict
    ig_samples_per_object: float | None = None
    time: list | None = None
    vs_time: dict | None = None
    stopping: dict | None = None
    ties: list | None = None
    tie_rule_share: float | None = None

    def __getitem__(self, key):
        return getattr(self, key)


@dataclasses.dataclass
class EvaluationResult:
    """The result of :func:`evaluate`; ``result["greedy"]`` is the :class:`MethodResult` of greedy.

    ``n_models`` is the size of the ensemble that decided (1: one model);
    ``n_categories``, ``full_posterior`` and every score are the first model's.
    """

    methods: list
    initial: list
    candidates: list
    n_samples: int
    seeds: int
    objects: list
    object_seeds: list
    reference: list
    reference_rule: str
    n_categories: int
    full_posterior: list
    per_method: dict
    wall: dict = dataclasses.field(default_factory=dict)
    n_models: int = 1

    def __getitem__(self, method: str) -> MethodResult:
        try:
            return self.per_method[method]
        except KeyError:
            raise KeyError(f"no method {method!r} in this evaluation ({self.methods})") from None

    def __contains__(self, method) -> bool:
        return method in self.per_method

    def to_json(self) -> dict:
        """A JSON-ready dict (NaN and infinities become None); wall-clock times only under ``"wall"``."""
        doc = {k: v for k, v in dataclasses.asdict(self).items() if k != "per_method"}
        for m, r in self.per_method.items():
            doc[m] = {k: v for k, v in dataclasses.asdict(r).items() if v is not None}
        return _strict(doc)

    def to_text(self) -> str:
        """A plain-text table."""
        ens = f"; an ensemble of {self.n_models} models (scored on the first)" if self.n_models > 1 else ""
        lines = [f"initial {','.join(self.initial)}; {len(self.objects)} objects; K = {self.n_samples}; seeds {self.seeds}; "
                 f"reference: {self.reference_rule}{ens}"]
        n_steps = len(self.candidates) + 1
        lines.append("method    " + "".join(f"  KL@{s:<3d}" for s in range(n_steps)) + "   acc@0  acc@1  acc@end  IG evals (sd)")
        for m in self.methods:
            r = self.per_method[m]
            kl = "".join(f"  {v:6.3f}" for v in r.kl)
            ev = r.ig_evaluations
            lines.append(f"{m:<10s}{kl}   {r.accuracy[0]:5.2f}  {r.accuracy[min(1, n_steps - 1)]:5.2f}  {r.accuracy[-1]:5.2f}"
                         f"    {ev['mean']:.1f} ({ev['sd']:.1f})")
        for m in self.methods:
            if self.per_method[m].time is not None:
                lines.append(f"{m}: mean cost spent per step " + ", ".join(f"{t:.0f}" for t in self.per_method[m].time))
        st = self.per_method["greedy"].stopping if "greedy" in self.per_method else None
        if st:
            end = st["run_to_end"]
            lines.append(f"stopping rules replayed on greedy's runs (run to the end: KL {end['kl']:.3f}, accuracy {end['accuracy']:.2f}):")
            for rule, d in (("best IG <", st["gain_below"]), ("top p >", st["confidence_above"])):
                for thr, r in d.items():
                    extra = f", {r['seconds_saved']:.0f} s saved" if "seconds_saved" in r else ""
                    lines.append(f"  {rule} {thr:>5s}: {r['actions_saved']:.2f} actions saved{extra}, KL {r['kl']:.3f}, "
                                 f"accuracy {r['accuracy']:.2f}")
        return "\n".join(lines)


def _strict(x):
    """Replace NaN / infinities by None and numpy scalars / arrays by Python values, recursively."""
    if isinstance(x, dict):
        return {str(k): _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    if isinstance(x, np.ndarray):
        return _strict(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, frozenset):
        return sorted(x)
    return x


# ---------------------------------------------------------------------------
# One object
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class _Run:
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
class _Setup:
    """What every object's runs share: one ActivePerception per model (the first scores)."""

    aps: tuple
    initial: tuple
    methods: tuple
    cand: list
    options: dict

    @property
    def ap(self) -> ActivePerception:
        """The first model's (the one that scores)."""
        return self.aps[0]


def _perceivers(models, actions, **settings) -> tuple:
    """One :class:`~mhdp.active.ActivePerception` per model, on the same actions and recognition settings."""
    return tuple(ActivePerception(m, actions, **settings) for m in models)


def _object_caches(aps, full_obs: dict, object_seed: int) -> list:
    """The object's recognition caches, one per model, seeded as a :class:`~mhdp.session.Session` of ``object_seed`` seeds its own."""
    caches = [ap.cache(s) for ap, s in zip(aps, ensemble_seeds(len(aps), object_seed))]
    for c in caches:
        c.add(full_obs)
    return caches


def _object_runs(setup: _Setup, full_obs: dict, ref_j: int, object_seed: int, keep_details: bool) -> dict:
    """Every method on one object (paired: they share its recognitions, one cache per model)."""
    ap = setup.ap
    caches = _object_caches(setup.aps, full_obs, object_seed)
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
            out[meth] = _adaptive_run(setup, meth, caches, cand, object_seed, curves, keep_details)
            if keep_details:
                seq = out[meth].sequence
                out[meth].posteriors = [cache(state(seq[:step])).posterior.tolist() for step in range(n_steps + 1)]
        else:
            out[meth] = _exhaustive_run(meth, cand, n_steps, lambda A: score(state(A)))
    return {"runs": out, "full": p_full}


def _adaptive_run(setup, meth, caches, cand, object_seed, curves, keep_details) -> _Run:
    opt = setup.options
    s = Session([ap.model for ap in setup.aps], list(setup.initial), method=meth, actions={a: setup.ap.actions[a] for a in cand},
                costs=opt["costs"], time_budget=opt["time_budget"], stop_gain=opt["stop_gain_below"],
                stop_confidence=opt["stop_confidence_above"], n_samples=setup.ap.n_samples,
                n_chains=setup.ap.n_chains, burn_in=setup.ap.burn_in, n_resamples=setup.ap.n_resamples,
                mc=opt["mc"], combine=opt["combine"], calibrate=setup.ap.calibrate, random_state=object_seed, cache=caches,
                target=setup.ap.target)
    while True:
        sug = s.suggest()
        if sug.action is None:
            break
        s.observe(sug.action)
    res = s.result()
    seq = list(res.sequence)
    kl, acc, spent = curves(seq, opt["costs"])
    run = _Run(kl, acc, spent, seq, res.n_evaluations, int(sum(s._objective.samples_used)),
               ties={int(k): list(v) for k, v in res.ties.items()})
    if keep_details:
        run.gains = [{a: float(v) for a, v in g.items()} for g in res.gains]
    return run


def _exhaustive_run(meth, cand, n_steps, score) -> _Run:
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
    return _Run(kl, acc, np.arange(n_steps + 1, dtype=float), seq, 0, 0)


# ---------------------------------------------------------------------------
# The protocol
# ---------------------------------------------------------------------------


def _check_methods(methods) -> tuple:
    methods = tuple(methods)
    if not methods:
        raise InputError(f"name at least one method: {', '.join(EVAL_METHODS)}")
    for m in methods:
        if m not in EVAL_METHODS:
            raise InputError(f"unknown method {m!r}; choose from {', '.join(EVAL_METHODS)}")
    if len(set(methods)) != len(methods):
        raise InputError(f"a method is named twice: {list(methods)}")
    return methods


def _setup(models, test, initial, methods, actions, n_samples, n_chains, burn_in, n_resamples, options,
           calibrate=True, target="category") -> _Setup:
    model = models[0]  # the models are checked alike (check_ensemble)
    model._check_fitted()
    methods = _check_methods(methods)
    initial = tuple(initial)
    if not initial:
        raise InputError("name at least one initial (observed) modality")
    for m in initial:
        if m not in model.modalities_:
            raise InputError(f"unknown initial modality {m!r}; the model has {list(model.modalities_)}")
    unknown = [m for m in test.modalities if m not in model.modalities_]
    if unknown:
        raise InputError(f"the test data has modality {unknown[0]!r}, which the model does not know ({list(model.modalities_)})")
    wrong = [m for m in test.modalities if test.dims[m] != model.dims_[m]]
    if wrong:
        raise InputError(f"the test data's modality {wrong[0]!r} has {test.dims[wrong[0]]} bins, the model {model.dims_[wrong[0]]}")
    aps = _perceivers(models, actions, n_samples=n_samples, burn_in=burn_in, n_chains=n_chains, n_resamples=n_resamples,
                      calibrate=calibrate, target=target)
    ap = aps[0]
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
    return _Setup(aps, initial, methods, cand, options)


def _summarise(meth: str, runs: list, n_seeds: int, costs, cand) -> MethodResult:
    """Average the runs of one method (``runs[s][o]``: seed s, object o)."""
    kl = np.array([[r.kl for r in row] for row in runs])  # (seeds, objects, steps)
    acc = np.array([[r.acc for r in row] for row in runs])
    ev = np.array([r.n_evaluations for row in runs for r in row], dtype=np.float64)
    first = runs[0]
    res = MethodResult(
        kl=kl.mean(axis=(0, 1)).tolist(),
        kl_sd_over_seeds=kl.mean(axis=1).std(axis=0).tolist() if n_seeds > 1 else None,
        kl_per_object=kl.mean(axis=0).tolist(),
        accuracy=acc.mean(axis=(0, 1)).tolist(),
        accuracy_per_object=acc.mean(axis=0).tolist(),
        recognized_per_step=acc.sum(axis=1).mean(axis=0).tolist(),
        sequences=[r.sequence for r in first],
        gains=[r.gains for r in first] if meth in ADAPTIVE_METHODS else [],
        posteriors=[r.posteriors for r in first] if meth in ADAPTIVE_METHODS else [],
        ig_evaluations={"mean": float(ev.mean()) if ev.size else 0.0, "sd": float(ev.std(ddof=1)) if ev.size > 1 else 0.0,
                        "per_object": ev.tolist()},
    )
    if meth in ADAPTIVE_METHODS:
        res.ig_samples_per_object = float(np.mean([r.samples for row in runs for r in row]))
        if meth != "random":
            res.ties = [r.ties for r in first]
            taken = sum(len(r.sequence) for row in runs for r in row)
            res.tie_rule_share = sum(len(r.ties) for row in runs for r in row) / taken if taken else 0.0
        if costs:
            tm = np.array([[r.spent for r in row] for row in runs])
            res.time = tm.mean(axis=(0, 1)).tolist()
            res.vs_time = _curves_vs_time(tm, kl, acc, costs, cand)
    if meth == "greedy":
        res.stopping = stopping_analysis({"gains": res.gains, "posteriors": res.posteriors, "sequences": res.sequences},
                                         kl[0], acc[0], costs=costs)
    return res


def evaluate(model, test, initial: Sequence[str], methods: Sequence[str] = ("greedy", "lazy", "random"), *, actions=None,
             n_samples: int = 5000, n_chains: int = 4, burn_in: int = 100, n_resamples: int = 1, seeds: int = 1,
             random_state=0, reference="auto", objects=None, costs=None, time_budget=None, stop_gain_below=None,
             stop_confidence_above=None, mc: AdaptiveMC | None = DECISION_MC, combine: str = "joint",
             calibrate: bool = True, target: str = "category", progress: bool = False, workers: int | None = 1, backend: str = "processes",
             ray_address: str | None = None, threads: int | None = None) -> EvaluationResult:
    """The simulated active-perception protocol of sections 5 and 6 of the paper.

    Methods: ``greedy`` (Algorithm 1), ``lazy`` (Algorithm 2, Minoux),
    ``random``, and the exhaustive baselines over all sets of actions:
    ``best`` / ``worst`` (the set of each size with the lowest / highest KL,
    chosen after the fact) and ``average`` (the mean over all orders, which
    equals the mean over all sets of each size). Every method sees the same
    recognitions of each object (paired comparison).

    Parameters
    ----------
    model : MHDP or sequence of MHDP
        A fitted model, or an ensemble (a list or tuple of models fitted on
        the same data with different seeds, :func:`mhdp.ensemble.fit_ensemble`;
        checked by :func:`mhdp.ensemble.check_ensemble`). With an ensemble,
        greedy and lazy decide by the information gain averaged over the
        models, as ``Session(models, ...)`` does: model ``c`` recognises each
        object from its own cache seeded ``ensemble_seeds(C, object_seed)[c]``,
        so a session ``Session(models, ..., random_state=object_seeds[s][j])``
        fed the object's observations makes the same choices. Scoring stays on
        the first model -- the KL to its full-information posterior, accuracy
        by its categories, the best / worst / average sets by its KL -- since
        categories are not aligned across models; except that with
        ``reference="label-posterior"`` the most probable label is that of
        the ensemble's averaged label posterior
        (:func:`mhdp.labels.mean_label_posterior`, what
        :attr:`mhdp.session.Session.label_posterior` reports): labels are shared
        by the models, so that is the ensemble's answer. An ensemble of one
        model gives the single model's result bit for bit.
    test : Dataset
        The test objects; a modality an object lacks (all-zero row) is
        simply never revealed: its final state is what it has.
    initial : sequence of str
        The modalities observed at the start.
    methods : sequence of str
    actions : dict, optional
        Action -> modalities (default: the model's actions).
    n_samples, n_chains, burn_in, n_resamples
        Recognition settings (see :class:`mhdp.active.ActivePerception`).
    seeds : int, default=1
        Repeat the protocol with this many seeds (means over seeds are reported).
    random_state : None, int or numpy.random.Generator, default=0
        Seed s of the run gives object j the seed ``object_seeds[s][j]``: a
        :class:`mhdp.session.Session` with ``random_state=object_seeds[s][j]``
        fed that object's observations makes the same choices.
    reference : {"auto", "labels", "twins", "label-posterior"} or array
        See :func:`reference_categories`. With ``"label-posterior"``,
        ``accuracy`` is the share of objects whose most probable label is
        their label.
    objects : sequence of int, optional
        Indices of the test objects to evaluate (default: all).
    costs, time_budget, stop_gain_below, stop_confidence_above, mc, combine, calibrate, target
        As for :class:`mhdp.session.Session` (``stop_gain``, ``stop_confidence``); ``mc``
        defaults to :data:`mhdp.active.DECISION_MC` (near-ties draw more
        recognitions, then a tie rule; the reproductions of
        :mod:`mhdp.experiments` pass ``mc=None``, the paper's single estimate).
    progress : bool
        Show a progress bar (one bar across all workers).
    workers : int or None, default=1
        Run the tasks (one object for one seed, all its methods together) on
        this many worker processes, or with ``backend="ray"`` this many Ray
        tasks in flight (None: as many as the cluster's CPUs allow). 1 with
        the processes backend runs in this process. The result is bit for
        bit the serial one whatever ``workers`` and ``backend``: only
        ``wall`` differs.
    backend : {"processes", "ray"}, default="processes"
        Local processes (``spawn``; a worker that dies has its tasks rerun
        on a fresh pool), or Ray (``pip install 'mhdp[ray]'``; failed tasks
        are retried). See :mod:`mhdp._parallel`.
    ray_address : str, optional
        The Ray cluster to use (default: the one this process has
        initialised, else a new local one with ``workers x threads`` CPUs).
    threads : int, optional
        numba kernel threads per worker. Default: ``cores // workers`` for
        processes (so that workers x threads <= cores), 1 for Ray (each task
        asks Ray for ``threads`` CPUs); in this process (``workers=1``),
        numba's own setting unless given.

    Returns
    -------
    EvaluationResult
        ``n_models`` is the ensemble's size (1 for one model).
    """
    models = as_models(model)
    model = models[0]
    rng = check_random_state(random_state)
    seeds = check_int("seeds", seeds, minimum=1)
    options = {"costs": None if costs is None else dict(costs), "time_budget": time_budget, "stop_gain_below": stop_gain_below,
               "stop_confidence_above": stop_confidence_above, "mc": mc, "combine": combine, "label_tables": None}
    setup = _setup(models, test, initial, methods, actions, n_samples, n_chains, burn_in, n_resamples, options, calibrate,
                   target)
    ref, rule = reference_categories(model, test, reference)
    if rule == "label-posterior":  # accuracy by the most probable label (plain data: it travels to the workers)
        tables = check_label_tables([label_table(m) for m in models])
        setup.options["label_tables"] = [{"labels": t.labels.tolist(), "prob": t.prob.tolist()} for t in tables]
    idx = list(range(test.n_objects)) if objects is None else [check_int("object index", j, 0, test.n_objects - 1) for j in objects]
    seed_runs = [spawn_seed(rng) for _ in range(seeds)]
    object_seeds = [[s + j for j in idx] for s in seed_runs]
    workers, backend, threads = _check_execution(workers, backend, threads)
    # every task is (position, row in ``counts``, reference, object seed, keep details); its seed is fixed above
    counts = {m: test.counts[m][idx] for m in test.modalities}  # the evaluated objects' rows, as arrays
    tasks = [(s * len(idx) + oi, oi, int(ref[j]), object_seeds[s][oi], s == 0) for s in range(seeds) for oi, j in enumerate(idx)]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), desc="evaluate", unit="object", leave=False, disable=None)
    t0 = _time.perf_counter()
    try:
        results = _run_tasks(setup, models, counts, tasks, workers, backend, threads, ray_address, bar)
    except _par._TaskError as exc:
        raise InputError(f"test object {test.object_ids[idx[exc.row]]!r}: {exc.message}") from None
    finally:
        if bar is not None:
            bar.close()
    seconds = _time.perf_counter() - t0
    runs = {m: [[results[s * len(idx) + oi]["runs"][m] for oi in range(len(idx))] for s in range(seeds)] for m in setup.methods}
    full = [results[oi]["full"].tolist() for oi in range(len(idx))]
    task_s = [r["seconds"] for r in results]
    serial = workers == 1 and backend == "processes"
    if threads is None:
        threads = _par.kernel_threads() if serial else _par.default_threads(workers or 1, backend)
    wall = {"seconds": seconds, "workers": workers, "backend": "serial" if serial else backend, "threads": threads, "tasks": len(tasks), "task_seconds_total": float(sum(task_s)),
            "task_seconds_mean": float(np.mean(task_s))}
    per_method = {m: _summarise(m, runs[m], seeds, options["costs"], setup.cand) for m in setup.methods}
    return EvaluationResult(methods=list(setup.methods), initial=list(setup.initial), candidates=list(setup.cand),
                            n_samples=setup.ap.n_samples, seeds=seeds, objects=[test.object_ids[j] for j in idx],
                            object_seeds=object_seeds, reference=[int(ref[j]) for j in idx], reference_rule=rule,
                            n_categories=model.n_categories_, full_posterior=full, per_method=per_method,
                            wall=wall, n_models=len(models))


def _check_execution(workers, backend, threads):
    if backend not in _par.BACKENDS:
        raise InputError(f"backend must be one of {', '.join(_par.BACKENDS)}, got {backend!r}")
    if workers is None:
        if backend != "ray":
            raise InputError("workers=None (as many as the cluster allows) needs backend='ray'")
    else:
        workers = check_int("workers", workers, minimum=1)
    if threads is not None:
        threads = check_int("threads", threads, minimum=1)
    return workers, backend, threads


def _run_tasks(setup, models, counts, tasks, workers, backend, threads, ray_address, bar) -> list:
    """The results of the tasks in task order: in this process, or on workers (:mod:`mhdp._parallel`)."""
    def tick(_res):
        if bar is not None:
            bar.update(1)

    if workers == 1 and backend == "processes":
        previous = None
        if threads is not None:
            import numba

            previous = numba.get_num_threads()
            _par._set_threads(threads)
        try:
            out = []
            for task in tasks:
                res = _par.run_task(setup, counts, task)
                if "error" in res:
                    raise _par._TaskError(res["row"], res["error"])
                res["runs"] = {m: _Run(**d) for m, d in res["runs"].items()}
                out.append(res)
                tick(res)
            return out
        finally:
            if previous is not None:
                _par._set_threads(previous)
    spec = {"initial": list(setup.initial), "methods": list(setup.methods), "cand": list(setup.cand),
            "actions": {a: list(v) for a, v in setup.ap.actions.items()}, "n_samples": setup.ap.n_samples,
            "n_chains": setup.ap.n_chains, "burn_in": setup.ap.burn_in, "n_resamples": setup.ap.n_resamples,
            "calibrate": setup.ap.calibrate, "target": setup.ap.target, "options": dict(setup.options, mc=None if setup.options["mc"] is None else dataclasses.asdict(setup.options["mc"])),
            "counts": counts}
    out = _par.run_tasks(spec, models, tasks, workers=workers, backend=backend, threads=threads, ray_address=ray_address,
                         on_result=tick)
    for res in out:
        res["runs"] = {m: _Run(**d) for m, d in res["runs"].items()}
    return out


def _curves_vs_time(tm, kl, acc, costs, cand):
    """KL and accuracy against time spent: at each time t, the state reached by time t (mean over runs)."""
    total = float(sum(costs[a] for a in cand))
    grid = np.unique(np.concatenate([[0.0], np.linspace(0, total, 41), tm[np.isfinite(tm)].ravel()]))
    t = tm.reshape(-1, tm.shape[-1])
    k = kl.reshape(-1, kl.shape[-1])
    a = acc.reshape(-1, acc.shape[-1])
    kl_t, acc_t = [], []
    for g in grid:
        # index of the last step whose cumulative time is <= g (step 0 always is)
        i = np.maximum((np.nan_to_num(t, nan=np.inf) <= g + 1e-9).sum(axis=1) - 1, 0)
        kl_t.append(float(np.mean(k[np.arange(k.shape[0]), i])))
        acc_t.append(float(np.mean(a[np.arange(a.shape[0]), i])))
    return {"time": grid.tolist(), "kl": kl_t, "accuracy": acc_t}


def stopping_analysis(entry: dict, kl_first_seed, acc_first_seed, costs=None, gain_thresholds=(0.01, 0.05, 0.1, 0.2, 0.5),
                      confidence_thresholds=(0.8, 0.9, 0.95, 0.99)) -> dict:
    """What stopping rules would have saved along greedy's runs, and what they would have given up.

    Greedy evaluates every remaining action at every step, so the rule
    "stop when the best remaining IG is below tau" and the rule "stop when
    the top category's probability exceeds p" can be replayed exactly on its
    recorded trajectory (first seed): the run stops at the first step where
    the rule fires, and its KL and accuracy are those of that step.

    Returns, per rule and threshold, the mean number of actions (and
    seconds, with costs) saved, the mean final KL, and the accuracy, beside
    those of running to the end.
    """
    gains = entry["gains"]
    posts = entry["posteriors"]
    seqs = entry["sequences"][: len(gains)]
    klo = np.asarray(kl_first_seed)
    acco = np.asarray(acc_first_seed)
    n = len(gains)
    if n == 0:
        return {}
    n_steps = klo.shape[1] - 1

    def replay(stop_at):
        steps = np.array([stop_at(j) for j in range(n)])
        saved = n_steps - steps
        res = {"actions_saved": float(saved.mean()), "kl": float(np.mean(klo[np.arange(n), steps])),
               "accuracy": float(np.mean(acco[np.arange(n), steps]))}
        if costs:
            res["seconds_saved"] = float(np.mean([sum(costs[a] for a in seqs[j][steps[j]:]) for j in range(n)]))
        return res

    def by_gain(tau):
        def stop_at(j):
            for step, g in enumerate(gains[j][:n_steps]):
                if g and max(g.values()) < tau:
                    return step
            return n_steps
        return stop_at

    def by_conf(p):
        def stop_at(j):
            for step in range(n_steps):
                if max(posts[j][step]) > p:
                    return step
            return n_steps
        return stop_at

    out = {"run_to_end": {"actions_saved": 0.0, "kl": float(klo[:, -1].mean()), "accuracy": float(acco[:, -1].mean())},
           "gain_below": {str(t): replay(by_gain(t)) for t in gain_thresholds},
           "confidence_above": {str(p): replay(by_conf(p)) for p in confidence_thresholds}}
    return out


def compare_adaptive_mc(model, test, initial, methods=("greedy", "lazy"), mc: AdaptiveMC | None = None, *, actions=None,
                        n_samples: int = 5000, n_chains: int = 4, objects=None, random_state=0, progress: bool = False,
                        calibrate: bool = True) -> dict:
    """Adaptive Monte Carlo against fixed K, decision by decision, on the states of the fixed-K runs.

    For every object, the fixed-K run of each method is replayed; at every
    step, from the same recognition (same posterior samples), the decision is
    taken again (a) with adaptive Monte Carlo and (b) with fixed K but a
    different stream of virtual observations, and (c) with fixed K on a new
    recognition chain (how often fixed K agrees with itself). Returns the
    shares of decisions that agree with the fixed-K choice, the regret of each
    choice against an independent K-sample scoring of every candidate, the IG
    evaluation time of each, and the samples used.

    ``model`` may be an ensemble (a sequence of models, as for
    :func:`evaluate`): every decision is then the ensemble's
    (:class:`mhdp.ensemble.EnsembleObjective`, model ``c`` recognising from its
    own cache seeded ``ensemble_seeds(C, object_seed)[c]``) and the
    independent scoring is the mean of the models' gains. An ensemble of one
    model gives the single model's result.
    """
    models = as_models(model)
    mc = mc or AdaptiveMC()
    rng = check_random_state(random_state)
    aps = tuple(ActivePerception(m, actions, n_samples=n_samples, n_chains=n_chains, random_state=rng, calibrate=calibrate)
                for m in models)
    cand = remaining_actions(aps[0].actions, initial)
    idx = list(range(test.n_objects)) if objects is None else list(objects)
    seed = spawn_seed(rng)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(idx) * len(methods), desc="adaptive MC vs fixed K", leave=False, disable=None)
    out = {}
    try:
        for meth in methods:
            tally = _McTally()
            for j in idx:
                _compare_object(aps, test.observation(j), initial, cand, meth, mc, [seed, j], tally)
                if bar is not None:
                    bar.update(1)
            out[meth] = tally.summary()
    finally:
        if bar is not None:
            bar.close()
    return {"n_samples": n_samples, "mc": dataclasses.asdict(mc), "initial": list(initial), "n_models": len(models),
            "objects": [test.object_ids[j] for j in idx], **out}


@dataclasses.dataclass
class _McTally:
    decisions: int = 0
    same_as_fixed: int = 0
    fixed_rerun_same: int = 0
    fixed_new_chain_same: int = 0
    within_2se: int = 0
    regret_fixed: list = dataclasses.field(default_factory=list)
    regret_adaptive: list = dataclasses.field(default_factory=list)
    t_fixed: float = 0.0
    t_adaptive: float = 0.0
    t_recognition: float = 0.0
    samples: list = dataclasses.field(default_factory=list)

    def summary(self) -> dict:
        n = max(self.decisions, 1)
        return {"decisions": self.decisions, "share_same_as_fixed": self.same_as_fixed / n,
                "share_fixed_rerun_same": self.fixed_rerun_same / n, "share_fixed_new_chain_same": self.fixed_new_chain_same / n,
                "regret_fixed": float(np.mean(self.regret_fixed)) if self.regret_fixed else 0.0,
                "regret_adaptive": float(np.mean(self.regret_adaptive)) if self.regret_adaptive else 0.0,
                "share_adaptive_within_2se_of_best": self.within_2se / n,
                "ig_seconds_fixed": self.t_fixed, "ig_seconds_adaptive": self.t_adaptive,
                "time_ratio": self.t_adaptive / max(self.t_fixed, 1e-12), "recognition_seconds": self.t_recognition,
                "mean_samples_per_evaluation": float(np.mean(self.samples)) if self.samples else 0.0}


def _compare_object(aps, full_obs, initial, cand, meth, mc, seed, tally: _McTally) -> None:
    C = len(aps)
    object_seed = int(np.random.SeedSequence(seed).generate_state(1)[0])
    caches = [ap.cache(s) for ap, s in zip(aps, ensemble_seeds(C, object_seed))]
    for cache in caches:
        cache.add(full_obs)
    method = "greedy" if meth == "greedy" else "lazy"
    ap0 = aps[0]
    remaining = list(cand)

    def streams(*tag):
        """One generator per model: the single model's stream for model 0, so an ensemble of one is that model."""
        return [np.random.default_rng([*seed, *tag] + ([c] if c else [])) for c in range(C)]

    for step in range(len(cand) - 1):  # the last action is no decision
        key = frozenset(initial) | frozenset(m for a in cand if a not in remaining for m in ap0.actions[a])
        t0 = _time.perf_counter()
        for cache in caches:
            cache(key)
        tally.t_recognition += _time.perf_counter() - t0

        def decide(tag, mc_=None, with_caches=caches):
            objs = [AdaptiveObjective(ap, key, None, candidates=remaining, random_state=r, mc=mc_, cache=k)
                    for ap, k, r in zip(aps, with_caches, streams(step, tag))]
            obj = objs[0] if C == 1 else EnsembleObjective(objs)
            t1 = _time.perf_counter()
            res = _sel.select(obj, method, 1, evaluate_last=True)
            return res.sequence[0], _time.perf_counter() - t1, obj.samples_used

        ref, dt, _ = decide(1)
        tally.t_fixed += dt
        again, _, _ = decide(2)
        # fixed K with new recognition chains: how much the chains alone move the decision
        fresh_seed = int(np.random.SeedSequence([*seed, step, 4]).generate_state(1)[0])
        fresh = [k.rechain(s) for k, s in zip(caches, ensemble_seeds(C, fresh_seed))]
        tally.fixed_new_chain_same += decide(5, with_caches=fresh)[0] == ref
        choice, dt, used = decide(3, mc)
        tally.t_adaptive += dt
        tally.samples.extend(used)
        tally.fixed_rerun_same += again == ref
        tally.same_as_fixed += choice == ref
        # near-ties: an independent K-sample evaluation of every candidate (the mean over the models) scores both
        rrs = streams(step, 6)
        vals = {}
        for a in remaining:
            ests = [ap.set_gain(k(key), [a], random_state=r) for ap, k, r in zip(aps, caches, rrs)]
            vals[a] = (float(np.mean([e.value for e in ests])), float(np.sqrt(sum(e.stderr ** 2 for e in ests))) / C)
        best = max(v for v, _ in vals.values())
        tally.regret_fixed.append(best - vals[ref][0])
        tally.regret_adaptive.append(best - vals[choice][0])
        tally.within_2se += (best - vals[choice][0]) <= 2 * vals[choice][1]
        tally.decisions += 1
        remaining.remove(ref)


# ---------------------------------------------------------------------------
# Calibration of the information gain on held-out objects
# ---------------------------------------------------------------------------


def information_calibration(model, test, initial, *, actions=None, n_samples: int = 1000, n_chains: int = 4,
                            burn_in: int = 100, calibrate: bool = True, target: str = "category", objects=None,
                            random_state=0, progress: bool = False) -> dict:
    """Each action's predicted information gain beside what it really told, on objects the model has not seen.

    For every test object, recognised from the ``initial`` modalities, and
    every other action ``a`` whose modalities the object has: the predicted
    gain IG(a) (the estimate decisions use) and the information really
    gained, KL(P(k | initial, a) || P(k | initial)) -- the information gain is
    the expected value of that KL under the model, so on objects that follow
    the model the two agree on average (``ratio`` near 1); above 1 the model
    under-predicts what the action tells, below 1 it over-predicts. With
    ``target="labels"`` both are about the label (the label posterior's KL).
    With labels on both sides (``model.training_labels_`` and ``test.labels``)
    also the label-posterior accuracy before and after each action. Every
    action sees the same recognition from ``initial`` (one
    :class:`~mhdp.active.RecognitionCache` per object, seeded from
    ``random_state``).

    Parameters
    ----------
    model : MHDP
    test : Dataset
        Held-out objects with the modalities to compare.
    initial : sequence of str
        The modalities observed first.
    actions, n_samples, n_chains, burn_in, calibrate, target
        As for :class:`~mhdp.active.ActivePerception`.
    objects : sequence of int, optional
        Test objects to use (default all).
    random_state : None, int or numpy.random.Generator
    progress : bool

    Returns
    -------
    dict
        ``actions``: per action ``n`` (objects), ``predicted`` and
        ``realised`` (means, with standard errors ``predicted_se``,
        ``realised_se``), ``ratio`` (realised / predicted) and, with labels,
        ``accuracy_after``; ``accuracy_before``; ``top_agreement`` (the share
        of objects with two or more actions for which the action with the
        highest predicted gain also told the most); ``initial``, ``target``,
        ``objects``.
    """
    setup = _setup((model,), test, initial, ("random",), actions, n_samples, n_chains, burn_in, 1, {"costs": None},
                   calibrate=calibrate, target=target)
    ap, initial, cand = setup.ap, setup.initial, setup.cand
    rng = check_random_state(random_state)
    idx = list(range(test.n_objects)) if objects is None else [check_int("object", j, minimum=0, maximum=test.n_objects - 1)
                                                               for j in objects]
    labelled = getattr(model, "training_labels_", None) is not None and test.labels is not None
    table = (ap.label_table if ap.label_table is not None else label_table(model)) if (labelled or target == "labels") else None
    pred = {a: [] for a in cand}
    real = {a: [] for a in cand}
    right = {a: [] for a in cand}
    before, top = [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(idx), desc="information gain vs realised", leave=False, disable=None)
    try:
        for j in idx:
            seed = spawn_seed(rng)
            full = test.observation(j)
            if not all(m in full for m in initial):
                continue
            cache = ap.cache(seed)
            cache.add(full)
            r0 = cache(frozenset(initial))
            lab = int(test.labels[j]) if labelled else -1
            if lab >= 0:
                before.append(float(table.predict(r0) == lab))
            gains = {}
            for i, a in enumerate(cand):
                mods = frozenset(ap.actions[a])
                if not mods <= set(cache.observed):
                    continue
                g = ap.set_gain(r0, [a], random_state=np.random.default_rng([seed, i])).value
                r1 = cache(frozenset(initial) | mods)
                if target == "labels":
                    k = kl_divergence(table.posterior(r1), table.posterior(r0))
                else:
                    k = kl_divergence(r1.posterior, r0.posterior)
                pred[a].append(g)
                real[a].append(k)
                gains[a] = (g, k)
                if lab >= 0:
                    right[a].append(float(table.predict(r1) == lab))
            if len(gains) >= 2:
                top.append(float(max(gains, key=lambda a: gains[a][0]) == max(gains, key=lambda a: gains[a][1])))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    def mean_se(v):
        v = np.asarray(v, dtype=np.float64)
        if v.size == 0:
            return None, None
        return float(v.mean()), (float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else None)

    out = {}
    for a in cand:
        p, pse = mean_se(pred[a])
        r, rse = mean_se(real[a])
        out[a] = {"n": len(pred[a]), "predicted": p, "predicted_se": pse, "realised": r, "realised_se": rse,
                  "ratio": (r / p) if p else None, "accuracy_after": mean_se(right[a])[0]}
    return {"initial": list(initial), "target": target, "objects": [test.object_ids[j] for j in idx], "actions": out,
            "accuracy_before": mean_se(before)[0], "top_agreement": mean_se(top)[0]}
