"""Decisions averaged over several independently fitted models (Bayesian averaging over training chains).

One fitted :class:`~mhdp.model.MHDP` is one state of the training chain. Models
fitted with different seeds find the same partition of the training objects but
differ in how each object's features sit at tables, and that moves
near-equal information gains: on the authors' Experiment 1 data the first
action after vision agreed across *model* seeds for about 91% of (object, seed)
pairs, against 99% on one fixed model (``bench/bench_stability.py``). The
decision that does not hang on one training state maximises the information
gain averaged over C independently fitted models (each with its own training
state),

    IG_bar(a) = (1 / C) * sum_c IG_c(a),    SE(IG_bar(a)) = sqrt(sum_c SE_c(a)^2) / C,

the estimates of the C models being independent. A difference of two actions'
gains is paired within each model (the same posterior samples) and
independent between models, so its standard error is combined the same way.

* :func:`fit_ensemble` -- C models fitted with seeds derived from one;
* :class:`EnsembleObjective` -- the objective of :mod:`mhdp.selection` over C
  models (each its own :class:`mhdp.objectives.AdaptiveObjective`, its own
  recognition cache and seed);
* :func:`decide_ensemble` -- :meth:`mhdp.active.ActivePerception.decide` over C
  models: more recognitions for near-ties of the *averaged* gains, then the
  tie rule;
* :class:`EnsemblePlanObjective` -- :class:`mhdp.objectives.PlanObjective`
  over C models (planning several actions from the observed modalities only:
  ``mhdp.session.plan(aps, ...)``).

:class:`mhdp.session.Session`, :func:`mhdp.protocol.evaluate` and
:func:`mhdp.session.plan` accept a sequence of models (of ActivePerceptions
for ``plan``) in place of one and use these.

Categories are not aligned across models (category 3 of one model need not
be category 3 of another), so no posterior is averaged: a session reports the
first model's posterior and category, and every model's in
:attr:`mhdp.session.Session.posteriors`.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ._validation import check_int, check_random_state, is_int, spawn_seed
from .active import set_code
from .decision import Decided, combine, contenders, decision_loop, draw_value, ensemble_difference, mean_estimate
from .errors import InputError
from .infogain import IGEstimate
from .model import MHDP
from .objectives import PlanObjective, SetFunctionObjective, record_decision

__all__ = ["fit_ensemble", "ensemble_seeds", "check_ensemble", "as_models", "as_caches", "EnsembleObjective",
           "EnsemblePlanObjective", "decide_ensemble"]

#: The most models an ensemble may hold.
MAX_MODELS = 256


def ensemble_seeds(n_models: int, random_state=None) -> list:
    """The seeds of ``n_models`` models (or of their sessions) derived from one ``random_state``.

    An int ``s`` gives ``s`` itself first -- so an ensemble of one is the
    single model (or session) of that seed -- then, for ``c >= 1``, a 63-bit
    seed drawn from ``numpy.random.default_rng([s, 43, c])``: the seeds of
    ensembles of different ``s`` do not overlap (except by a 2^-63 chance),
    and the first ``c`` seeds of a larger ensemble are those of a smaller
    one. A Generator or None draws every seed from it.
    """
    n = check_int("n_models", n_models, minimum=1, maximum=MAX_MODELS)
    if is_int(random_state) and int(random_state) >= 0:
        s = int(random_state)
        return [s] + [spawn_seed(np.random.default_rng([s, 43, c])) for c in range(1, n)]
    rng = check_random_state(random_state)
    return [spawn_seed(rng) for _ in range(n)]


def fit_ensemble(dataset, n_models: int, random_state=None, **mhdp_params) -> list:
    """Fit ``n_models`` MHDPs on ``dataset``, each with its own seed (:func:`ensemble_seeds`).

    Parameters
    ----------
    dataset : Dataset
    n_models : int
        C >= 1.
    random_state : None, int or numpy.random.Generator
        An int gives the same models bit for bit; the first model is then
        ``MHDP(random_state=random_state, **mhdp_params).fit(dataset)``.
    **mhdp_params
        Passed to :class:`mhdp.model.MHDP` (all but ``random_state``).

    Returns
    -------
    list of MHDP
        The fitted models, in seed order (their seeds are their
        ``random_state`` parameters).
    """
    seeds = ensemble_seeds(n_models, random_state)
    return [MHDP(random_state=s, **mhdp_params).fit(dataset) for s in seeds]


def check_ensemble(models) -> tuple:
    """The models of an ensemble as a tuple, checked: fitted, with the same modalities, dimensions and actions.

    Raises :class:`~mhdp.errors.InputError` naming the first model that differs.
    """
    if isinstance(models, (str, bytes, Mapping)):
        raise InputError("an ensemble is a sequence of fitted models")
    try:
        models = tuple(models)
    except TypeError:
        raise InputError("an ensemble is a sequence of fitted models") from None
    if not models:
        raise InputError("an ensemble needs at least one fitted model")
    if len(models) > MAX_MODELS:
        raise InputError(f"an ensemble holds at most {MAX_MODELS} models, got {len(models)}")
    for c, m in enumerate(models):
        check = getattr(m, "_check_fitted", None)
        if not callable(check):
            raise InputError(f"model {c} of the ensemble is not an MHDP, got {type(m).__name__}")
        check()
    first = models[0]
    acts0 = getattr(first, "actions_", None)
    for c, m in enumerate(models[1:], start=1):
        if list(m.modalities_) != list(first.modalities_):
            raise InputError(f"model {c} of the ensemble has modalities {list(m.modalities_)}, "
                             f"model 0 has {list(first.modalities_)}")
        if dict(m.dims_) != dict(first.dims_):
            bad = next(k for k in first.modalities_ if m.dims_.get(k) != first.dims_.get(k))
            raise InputError(f"model {c} of the ensemble has {m.dims_.get(bad)} bins in modality {bad!r}, "
                             f"model 0 has {first.dims_.get(bad)}")
        acts = getattr(m, "actions_", None)
        norm = (lambda a: None if a is None else {k: list(v) for k, v in a.items()})
        if norm(acts) != norm(acts0):
            raise InputError(f"model {c} of the ensemble has actions {norm(acts)}, model 0 has {norm(acts0)}")
    return models


def as_models(model) -> tuple:
    """``model`` as the tuple of an ensemble's models: a list or tuple is checked (:func:`check_ensemble`), one model is ``(model,)``."""
    if isinstance(model, (list, tuple)):
        return check_ensemble(model)
    return (model,)


def as_caches(cache, models) -> list:
    """``cache`` (one :class:`~mhdp.active.RecognitionCache`, or a sequence) as one cache per model, each of its model."""
    caches = list(cache) if isinstance(cache, (list, tuple)) else [cache]
    if len(caches) != len(models):
        raise InputError(f"one recognition cache per model is needed: {len(models)} models, {len(caches)} caches")
    wrong = [c for c, (k, m) in enumerate(zip(caches, models)) if getattr(getattr(k, "ap", None), "model", None) is not m]
    if wrong:
        raise InputError(f"recognition cache {wrong[0]} is not one of model {wrong[0]} (one recognition cache per "
                         "model, in model order)")
    return caches


def decide_ensemble(aps: Sequence, caches: Sequence, actions: Sequence[str], mc, *, modalities=None, costs=None,
                    first: Sequence | None = None, memos: Sequence | None = None) -> Decided:
    """:meth:`mhdp.active.ActivePerception.decide` over C models: the best action by the gain averaged over them.

    Draw ``r`` of model ``c`` is ``caches[c].redraw(modalities, r)`` and its
    virtual observations are seeded as in
    :meth:`~mhdp.active.ActivePerception.decide` (``[seed_c, 1 +
    set_code(modalities), r, 1 + set_code(modalities of a)]``), so with one
    model the result is that of ``aps[0].decide`` bit for bit. The gain of an
    action in draw ``r`` is the mean of the C models' gains in that draw; its
    standard error, and that of a difference of two actions (paired within
    each model), is ``sqrt(sum_c se_c^2) / C``. Refinement (more draws for
    the actions in contention), the cap and the tie rule are those of
    :class:`mhdp.decision.AdaptiveMC`; a draw adds one recognition *per model*.

    Parameters
    ----------
    aps : sequence of ActivePerception
        One per model (the same actions).
    caches : sequence of RecognitionCache
        The object's recognitions, one cache per model (``caches[c].ap`` is
        ``aps[c]`` or one of the same model).
    actions : sequence of str
        The candidates, in tie-breaking order.
    mc : AdaptiveMC
    modalities : iterable of str, optional
        The observed set (default: all that the first cache holds).
    costs : dict, optional
        Action -> cost > 0; gains per unit cost are compared.
    first : sequence of mapping, optional
        Per model, action -> ``(IGEstimate, terms)`` already computed on draw 0
        (as for :meth:`~mhdp.active.ActivePerception.decide`).
    memos : sequence of dict, optional
        Per model, the evaluations of extra draws kept between calls.

    Returns
    -------
    Decided
        ``estimates`` are the averaged gains (mean over the draws of the
        per-draw means over the models; ``n_samples`` counts every sample of
        every model), ``draws`` the recognitions per model.
    """
    aps, caches = list(aps), list(caches)
    if not aps or len(aps) != len(caches):
        raise InputError(f"decide_ensemble needs one cache per model, got {len(aps)} models and {len(caches)} caches")
    actions = list(actions)
    if not actions:
        raise InputError("decide needs at least one candidate action")
    C = len(aps)
    first = [{} for _ in range(C)] if first is None else [dict(f or {}) for f in first]
    memos = [{} for _ in range(C)] if memos is None else list(memos)
    if len(first) != C or len(memos) != C:
        raise InputError("decide_ensemble needs first and memos per model")
    mods = frozenset(caches[0].observed if modalities is None else modalities)
    model0 = aps[0].model
    code = 1 + set_code(model0.modalities_, mods)
    mcode = {a: 1 + set_code(model0.modalities_, aps[0].actions[a]) for a in actions}
    w = {a: 1.0 / float(costs[a]) if costs is not None else 1.0 for a in actions}
    draws = {a: [] for a in actions}  # action -> per draw, a tuple over the models of (IGEstimate, phi, n_batches)

    def one(c, a, r):
        ap, cache, memo = aps[c], caches[c], memos[c]
        if r == 0:
            got = first[c].get(a)
            if got is not None and got[1][0] is not None and got[0].n_samples == cache(mods).samples.shape[0]:
                return got[0], got[1][0], got[1][1]
            if got is not None and got[1][0] is None and got[0].stderr == 0:
                return got[0], None, got[1][1]  # an exact value
        key = (cache.seed, mods, tuple(ap.actions[a]), r)
        if key not in memo:
            rec = cache(mods) if r == 0 else cache.redraw(mods, r)
            est, (phi, nb) = ap._gain_terms(rec, [a], random_state=np.random.default_rng([cache.seed, code, r, mcode[a]]))
            memo[key] = (est, phi, nb)
        return memo[key]

    def evaluate(a, r):
        draws[a].append(tuple(one(c, a, r) for c in range(C)))

    for a in actions:
        evaluate(a, 0)

    def result(choice, best, tied, gaps):
        est = {a: mean_estimate([(combine([e[0] for e in entry]),) for entry in d]) for a, d in draws.items()}
        return Decided(choice, est, {a: len(d) for a, d in draws.items()}, tied, gaps, best)

    def exact(group):
        return all(e[0].stderr == 0 for a in group for e in draws[a][-1])

    def top(z):
        return contenders(actions, draws, w, z, value=draw_value, difference=ensemble_difference)

    return decision_loop(actions, mc, costs, draws, evaluate, top, exact, result)


def _model_objectives(objectives, what: str, key) -> list:
    """The models' objectives of an ensemble objective as a list, checked: at least one, all alike in ``key(o)``."""
    objectives = list(objectives)
    if not objectives:
        raise InputError("an ensemble objective needs at least one model's objective")
    for c, o in enumerate(objectives[1:], start=1):
        if key(o) != key(objectives[0]):
            raise InputError(f"objective {c} of the ensemble has other {what} than objective 0")
    return objectives


class EnsembleObjective:
    """The robot's objective over C fitted models: every gain is the mean of the models' gains.

    Parameters
    ----------
    objectives : sequence of AdaptiveObjective
        One per model (each with its own :class:`~mhdp.active.RecognitionCache`
        and virtual-observation stream), on the same actions, observed
        modalities and ``reveal``.

    Notes
    -----
    ``gain_with_error(a)`` is ``IG_bar(a)`` with ``SE = sqrt(sum se_c^2) /
    C``; ``gain_with_error_vs`` is the same (a threshold on the mean does not
    settle any one model's estimate). :meth:`settle` is
    :func:`decide_ensemble`. :meth:`commit` reveals the observation once and
    adds it to every model's cache. :meth:`confidence` is the mean over the
    models of their top category's probability (it needs no alignment of
    categories).
    """

    adaptive = True

    def __init__(self, objectives: Sequence):
        self.objectives = _model_objectives(objectives, "actions or observed modalities",
                                            lambda o: (tuple(o.actions), o.modalities))
        o0 = self.objectives[0]
        self.actions = tuple(o0.actions)
        self.estimates = {}  # action -> its latest averaged IGEstimate
        self.decisions = []
        self._memos = [{} for _ in self.objectives]
        self.history = []

    # the state every model shares
    @property
    def mc(self):
        return self.objectives[0].mc

    @property
    def modalities(self) -> frozenset:
        return self.objectives[0].modalities

    @property
    def observed(self) -> dict:
        return self.objectives[0].observed

    @property
    def cache(self):
        """The first model's recognition cache."""
        return self.objectives[0].cache

    @property
    def recognition(self):
        """The first model's recognition (categories are not aligned across models)."""
        return self.objectives[0].recognition

    @property
    def recognitions(self) -> list:
        """Every model's recognition given everything observed so far."""
        return [o.recognition for o in self.objectives]

    @property
    def samples_used(self) -> list:
        """K of every evaluation, of every model."""
        return [k for o in self.objectives for k in o.samples_used]

    def gain_with_error(self, action: str):
        ests = []
        for o in self.objectives:
            value, err = o.gain_with_error(action)
            e = o.estimates.get(action)
            if e is None or e.value != value:  # combine="sum"/"max" keeps no estimate
                e = IGEstimate(float(value), float(err), 0, 0)
            ests.append(e)
        est = combine(ests)
        self.estimates[action] = est
        return est.value, est.stderr

    def gain_with_error_vs(self, action: str, threshold: float):
        """As :meth:`gain_with_error` (each model's estimate on its own target error)."""
        return self.gain_with_error(action)

    def gain(self, action: str) -> float:
        return self.gain_with_error(action)[0]

    def settle(self, actions: Sequence[str], costs: Mapping | None = None):
        """The step's choice among ``actions`` by the averaged gain, more draws for near-ties (:func:`decide_ensemble`).

        None when the objectives do not refine decisions (no ``mc``,
        ``mc.max_draws == 1``, or ``combine`` other than ``"joint"``).
        """
        o0 = self.objectives[0]
        if o0.mc is None or not o0.mc.decides or o0.combine != "joint" or len(actions) < 2:
            return None
        first = [{a: o._terms[a] for a in actions if a in o._terms and o.estimates.get(a) is o._terms[a][0]}
                 for o in self.objectives]
        d = decide_ensemble([o.ap for o in self.objectives], [o.cache for o in self.objectives], actions, o0.mc,
                            modalities=o0.modalities, costs=costs, first=first, memos=self._memos)
        return record_decision(d, self.estimates, o0.samples_used, self.decisions)

    def confidence(self) -> float:
        """The mean over the models of the probability of their posterior's top category."""
        return float(np.mean([np.max(o.recognition.posterior) for o in self.objectives]))

    def commit(self, action: str) -> None:
        """Take ``action`` in every model: its observation is revealed once and added to every model's cache."""
        got = {}
        o0 = self.objectives[0]
        reveal = o0._reveal
        if callable(reveal):
            mods = o0.ap.actions.get(action) if action in o0.ap.actions else None
            if mods is not None and any(m not in o.cache.observed for o in self.objectives for m in mods):
                got = reveal(action, mods)
                if not isinstance(got, Mapping):
                    raise InputError(f"the observation of action {action!r} must map modalities to counts")
                got = dict(got)
        for o in self.objectives:
            if got:
                o._reveal = got
            try:
                o.commit(action)
            finally:
                o._reveal = reveal
        self.history.append(action)


class EnsemblePlanObjective(PlanObjective):
    """Planning from the observed modalities over C models: F_bar(A) = (1 / C) sum_c F_c(A).

    A non-adaptive set function, so the optimizers of :mod:`mhdp.selection`
    (greedy, lazy greedy, the cost-aware dry run, brute force over
    :meth:`value`) run over it as over one model's
    :class:`~mhdp.objectives.PlanObjective`.

    Parameters
    ----------
    objectives : sequence of PlanObjective
        One per model (each on its own recognition of the object, with its own
        virtual-observation seed), on the same candidate actions.

    Notes
    -----
    The value of a set is the mean of the models' values and its standard
    error ``sqrt(sum_c se_c^2) / C`` (:attr:`errors`). The first step's
    choice is refined for near-ties by :func:`decide_ensemble` on the models'
    caches (when every objective has one and ``mc`` refines decisions);
    with one model everything is that model's :class:`PlanObjective` bit for
    bit.
    """

    adaptive = False

    def __init__(self, objectives: Sequence):
        self.objectives = _model_objectives(objectives, "candidate actions", lambda o: tuple(o.actions))
        o0 = self.objectives[0]
        self.ap = o0.ap
        self.recognition = o0.recognition
        self.cache = o0.cache if all(o.cache is not None for o in self.objectives) else None
        self.mc = o0.mc
        self.errors = {}
        self._decided = [None]

        def fn(subset: frozenset) -> float:
            if not subset:
                return 0.0
            est = combine([IGEstimate(o.value(subset), o.errors[subset], o.ap.n_samples, 0) for o in self.objectives])
            self.errors[subset] = est.stderr
            return est.value

        SetFunctionObjective.__init__(self, o0.actions, fn)

    @property
    def recognitions(self) -> list:
        """Every model's recognition the plan is made from."""
        return [o.recognition for o in self.objectives]

    def _decide(self, actions: Sequence[str], modalities: frozenset, costs: Mapping | None):
        """The refined first choice by the averaged gains (:func:`decide_ensemble`), reusing draw 0's evaluations."""
        first = [{a: o._terms[a] for a in actions if a in o._terms} for o in self.objectives]
        return decide_ensemble([o.ap for o in self.objectives], [o.cache for o in self.objectives], actions, self.mc,
                               modalities=modalities, costs=costs, first=first)
