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
gain averaged over the models, as ``Session(models, ...)`` does (``model`` may also be an
:class:`~mhdp.active.ActivePerception`), and the
scores stay the first model's.

:func:`evaluate` returns an :class:`EvaluationResult` (``to_json()``,
``to_text()``); with ``workers=N`` or ``backend="ray"`` its tasks (one object
for one seed, every method) run on worker processes or a Ray cluster
(:mod:`mhdp._parallel`; the tasks themselves are in :mod:`mhdp._tasks`) with the same result bit for bit;
the diagnostics (stopping rules replayed, adaptive Monte Carlo against fixed K, calibration of the information
gain) are in :mod:`mhdp.diagnostics`; :func:`reference_categories` says which category counts as correct for each
test object.
"""

from __future__ import annotations

import dataclasses
import time as _time
from typing import Sequence

import numpy as np

from . import _parallel as _par
from .active import RecognitionSettings, as_perceiver
from ._tasks import ADAPTIVE_METHODS, Run, make_setup
from ._validation import EVAL_METHODS, REFERENCES, check_int, check_random_state, spawn_seed
from .decision import DECISION_MC, AdaptiveMC
from .diagnostics import stopping_analysis
from .errors import InputError
from .labels import check_label_tables, label_table
from .selection import StopRule

__all__ = [
    "EVAL_METHODS",
    "REFERENCES",
    "EvaluationResult",
    "MethodResult",
    "evaluate",
    "reference_categories",
]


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
    # -1 is "no label": labels that are all -1 are no labels at all (as no labels.csv)
    if train_labels is not None and not np.any(np.asarray(train_labels) >= 0):
        train_labels = None
    test_labels = test.labels if test.labels is not None and np.any(np.asarray(test.labels) >= 0) else None
    has_labels = train_labels is not None and test_labels is not None
    ids = list(model.object_ids_)
    if reference in ("labels", "label-posterior") or (reference == "auto" and has_labels):
        if not has_labels:
            side = "the model's training data" if train_labels is None else "the test data"
            raise InputError(f"reference {reference!r} needs labels on both sides, and {side} has none "
                             "(no labels.csv, or every label -1)")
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
    :class:`mhdp.decision.AdaptiveMC`) and ``tie_rule_share`` the share of all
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
        lines = [f"initial {','.join(self.initial) or 'none (the prior)'}; {len(self.objects)} object{'' if len(self.objects) == 1 else 's'}; K = {self.n_samples}; seeds {self.seeds}; "
                 f"reference: {self.reference_rule}{ens}"]
        lines.append(f"acc@: {ACCURACY_RULES.get(self.reference_rule, self.reference_rule)}")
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


#: What counts as correct under each reference rule (the line that names it in :meth:`EvaluationResult.to_text`).
ACCURACY_RULES = {
    "labels": "the top category is the category holding most training objects of the object's label (reference "
              "labels; mhdp calibration scores the most probable label instead: --reference label-posterior)",
    "label-posterior": "the most probable label, sum_k P(k | X) P(label | k), is the object's label (reference "
                       "label-posterior, the rule of mhdp calibration)",
    "twins": "the top category is the category of the training object of the same id (reference twins)",
    "given": "the top category is the given reference category",
}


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


# ---------------------------------------------------------------------------
# The protocol
# ---------------------------------------------------------------------------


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


def evaluate(perceiver, test, initial: Sequence[str], methods: Sequence[str] = ("greedy", "lazy", "random"), *,
             actions=None, settings: RecognitionSettings | None = None, seeds: int = 1, random_state=0, reference="auto",
             objects=None, costs=None, stop: StopRule | None = None,
             mc: AdaptiveMC | None = DECISION_MC, combine: str = "joint", progress: bool = False,
             workers: int | None = 1, backend: str = "processes", ray_address: str | None = None,
             threads: int | None = None) -> EvaluationResult:
    """The simulated active-perception protocol of sections 5 and 6 of the paper.

    Methods: ``greedy`` (Algorithm 1), ``lazy`` (Algorithm 2, Minoux),
    ``random``, and the exhaustive baselines over all sets of actions:
    ``best`` / ``worst`` (the set of each size with the lowest / highest KL,
    chosen after the fact) and ``average`` (the mean over all orders, which
    equals the mean over all sets of each size). Every method sees the same
    recognitions of each object (paired comparison).

    Parameters
    ----------
    perceiver : ActivePerception, MHDP or sequence of MHDP
        The perceiver (:class:`mhdp.active.ActivePerception`), or a model or
        models from which one is built with ``actions`` and ``settings``
        (:func:`mhdp.active.as_perceiver`): a fitted model, or an ensemble (a list or tuple of models fitted on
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
    settings : RecognitionSettings, optional
        How objects are recognised (:class:`mhdp.active.RecognitionSettings`;
        default: the perceiver's, else ``RecognitionSettings()``).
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
    costs, stop, mc, combine
        As for :class:`mhdp.session.Session` (``stop``: :class:`mhdp.selection.StopRule`); ``mc``
        defaults to :data:`mhdp.decision.DECISION_MC` (near-ties draw more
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
    ap = as_perceiver(perceiver, actions, settings)
    models, model = ap.models, ap.model
    rng = check_random_state(random_state)
    seeds = check_int("seeds", seeds, minimum=1)
    stop = StopRule() if stop is None else stop
    if not isinstance(stop, StopRule):
        raise InputError(f"stop must be a StopRule, got {type(stop).__name__}")
    options = {"costs": None if costs is None else dict(costs), "stop": stop, "mc": mc, "combine": combine,
               "label_tables": None}
    setup = make_setup(ap, test, initial, methods, options)
    ref, rule = reference_categories(model, test, reference)
    if rule == "label-posterior":  # accuracy by the most probable label (plain data: it travels to the workers)
        tables = check_label_tables([label_table(m) for m in models])
        setup.options["label_tables"] = [{"labels": t.labels.tolist(), "prob": t.prob.tolist()} for t in tables]
    idx = list(range(test.n_objects)) if objects is None else [check_int("object index", j, 0, test.n_objects - 1) for j in objects]
    seed_runs = [spawn_seed(rng) for _ in range(seeds)]
    object_seeds = [[s + j for j in idx] for s in seed_runs]
    workers, backend, threads = _par.check_execution(workers, backend, threads)
    # every task is (position, row in ``counts``, reference, object seed, keep details); its seed is fixed above
    counts = {m: test.counts[m][idx] for m in test.modalities}  # the evaluated objects' rows, as arrays
    tasks = [(s * len(idx) + oi, oi, int(ref[j]), object_seeds[s][oi], s == 0) for s in range(seeds) for oi, j in enumerate(idx)]
    bar = None
    if progress:
        from ._progress import tqdm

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


def _run_tasks(setup, models, counts, tasks, workers, backend, threads, ray_address, bar) -> list:
    """The results of the tasks in task order: in this process, or on workers (:mod:`mhdp._parallel`)."""
    def tick(_res):
        if bar is not None:
            bar.update(1)

    plain = dict(setup.options, mc=None if setup.options["mc"] is None else dataclasses.asdict(setup.options["mc"]),
                 stop=setup.options["stop"].to_dict())
    out = _par.execute("evaluate", setup, plain, models, counts, tasks, workers=workers, backend=backend, threads=threads,
                       ray_address=ray_address, on_result=tick)
    for res in out:
        res["runs"] = {m: Run(**d) for m, d in res["runs"].items()}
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
