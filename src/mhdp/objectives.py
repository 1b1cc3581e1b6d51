"""Objectives: what the optimizers of :mod:`mhdp.selection` maximise.

An *objective* is a set function over actions seen only through marginal gains
(the protocol :class:`Objective`); the optimizers never look further. Kept here,
beside each other, in the spirit of apricot's split between objectives and
optimizers:

* :class:`SetFunctionObjective` wraps any ``fn(frozenset) -> float`` (a plain,
  non-adaptive set function; tests and exact baselines use it);
* :class:`PlanObjective` -- planning from the observed modalities only:
  F(A) = IG(z; X^A | observed), every set estimated from the same posterior samples;
* :class:`AdaptiveObjective` -- the robot's objective: after an action is
  committed its real observation is revealed (from stored data or a callback),
  the posterior is updated and later gains are conditioned on it.

The protocol
------------
``actions``
    The candidate action names, in a fixed order.  Ties between equal gains
    are always broken in favour of the action that comes first in this order.
``gain(action)``
    The marginal gain of ``action`` given the actions committed so far.
``commit(action)``
    Take ``action``.  An *adaptive* objective then reveals the real
    observation of that action, and later gains are conditioned on it; a
    *non-adaptive* objective just adds it to the committed set, and later
    gains are :math:`F(A \\cup a) - F(A)`.

Optional members, used when present:

``adaptive`` (bool)
    ``False`` declares a non-adaptive objective.  An objective without this
    attribute is treated as adaptive (it is never copied to plan ahead).
``gain_with_error(action) -> (value, stderr)``
    Used instead of ``gain`` (Monte Carlo objectives); the standard errors are
    kept in :attr:`mhdp.selection.SelectionResult.gain_errors`.
``gain_with_error_vs(action, threshold) -> (value, stderr)``
    Used for evaluations whose result is about to be compared with a known
    value (the best gain so far in a greedy step, the next stale bound in a
    lazy step): an adaptive Monte Carlo objective may stop refining its
    estimate once the comparison is settled.
``settle(actions, costs) -> Decided or None``
    Called by greedy once every remaining action has been evaluated, and by
    lazy greedy on the actions evaluated at the step (all of them at its
    first step) once its choice is fresh: the objective may refine the
    near-ties among them by more Monte Carlo draws and break a statistical
    tie by a rule (:meth:`mhdp.active.ActivePerception.decide`); the returned
    :class:`mhdp.decision.Decided` replaces their gains and the choice
    (``Decision.tied``, ``SelectionResult.ties``). Lazy greedy accepts it
    when the refined best is still above every stale bound, else evaluates
    the highest stale action and asks again. None leaves the step as it is.
``confidence() -> float``
    The probability of the most probable category, for the
    stop rule's ``confidence``.
``copy()``
    An independent copy of a non-adaptive objective, used for the dry run of
    the cost-aware optimizer (``copy.deepcopy`` otherwise).

The perception objectives take an :class:`mhdp.active.ActivePerception` over C >= 1 models (the models
joined to the estimator) but do not import it: they only call its ``members``' ``_gain_terms``,
``adaptive_gain`` and ``set_gain``, its ``decide``, ``caches``, ``check_caches``, ``streams`` and ``actions``.
With one model every value is that model's own bit for bit; with several, the mean over the models
(:func:`mhdp.decision.combine`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Iterable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from ._validation import check_random_state, remaining_actions, spawn_seed
from .decision import combine
from .errors import InputError
from .infogain import IGEstimate

if TYPE_CHECKING:  # annotations only: objectives do not import the active-perception layer
    from .active import ActivePerception
    from .decision import AdaptiveMC

__all__ = ["Objective", "SetFunctionObjective", "PlanObjective", "AdaptiveObjective", "check_action_names"]

@runtime_checkable
class Objective(Protocol):
    """What an optimizer sees of an objective.

    Attributes
    ----------
    actions : tuple of str
        All candidate action names, in a fixed order; ties between equal gains
        are broken in favour of the earlier action.

    Notes
    -----
    See the module docstring for the optional members ``adaptive``,
    ``gain_with_error``, ``gain_with_error_vs``, ``confidence`` and ``copy``.
    """

    actions: tuple[str, ...]

    def gain(self, action: str) -> float:
        """Marginal gain of ``action`` given the actions committed so far."""
        ...

    def commit(self, action: str) -> None:
        """Take ``action`` (and reveal its observation if adaptive)."""
        ...


class SetFunctionObjective:
    """A non-adaptive objective made from a set function.

    Parameters
    ----------
    actions : sequence of str
        The candidate actions, in tie-breaking order; names must be unique.
    fn : callable
        ``fn(frozenset_of_actions) -> float``, the set function :math:`F`.
        Each distinct set is evaluated once (values are cached, and the
        cache is shared with copies made by :meth:`copy`).

    Attributes
    ----------
    actions : tuple of str
    committed : tuple of str
        The actions committed so far, in order.
    adaptive : bool
        Always ``False``.
    n_calls : int
        Number of calls made to ``fn`` (cache misses), shared with copies.

    Notes
    -----
    ``gain(a)`` is :math:`F(A \\cup \\{a\\}) - F(A)`, where :math:`A` is the
    committed set.
    """

    adaptive = False

    def __init__(self, actions: Sequence[str], fn: Callable[[frozenset], float]):
        self.actions = check_action_names(actions)
        if not callable(fn):
            raise InputError("fn must be callable: fn(frozenset) -> float")
        self._fn = fn
        self._cache: dict[frozenset, float] = {}
        self._calls = [0]
        self._known = frozenset(self.actions)
        self.committed: tuple[str, ...] = ()
        self._set: frozenset = frozenset()

    @property
    def n_calls(self) -> int:
        return self._calls[0]

    def _value(self, subset: frozenset) -> float:
        try:
            return self._cache[subset]
        except KeyError:
            pass
        self._calls[0] += 1
        value = float(self._fn(subset))
        self._cache[subset] = value
        return value

    def _check(self, action: str) -> None:
        if action not in self._known:
            raise InputError(f"unknown action {action!r}; known actions: {list(self.actions)}")
        if action in self._set:
            raise InputError(f"action {action!r} has already been committed")

    def value(self, subset: Iterable[str] | None = None) -> float:
        """Return :math:`F` of ``subset`` (default: of the committed set)."""
        if subset is None:
            return self._value(self._set)
        subset = frozenset(subset)
        unknown = subset - self._known
        if unknown:
            raise InputError(f"unknown action(s) {sorted(unknown)}")
        return self._value(subset)

    def gain(self, action: str) -> float:
        """Return :math:`F(A \\cup \\{a\\}) - F(A)` for the committed set :math:`A`."""
        self._check(action)
        return self._value(self._set | {action}) - self._value(self._set)

    def commit(self, action: str) -> None:
        """Add ``action`` to the committed set."""
        self._check(action)
        self._set = self._set | {action}
        self.committed = self.committed + (action,)

    def copy(self) -> "SetFunctionObjective":
        """Return an independent copy (same committed set, shared cache)."""
        new = object.__new__(SetFunctionObjective)
        new.actions = self.actions
        new._fn = self._fn
        new._cache = self._cache
        new._calls = self._calls
        new._known = self._known
        new.committed = self.committed
        new._set = self._set
        return new

    def __repr__(self) -> str:
        return f"SetFunctionObjective(actions={list(self.actions)}, committed={list(self.committed)})"


def check_action_names(actions) -> tuple[str, ...]:
    if isinstance(actions, str):
        raise InputError("actions must be a sequence of action names, not a single string")
    try:
        actions = tuple(actions)
    except TypeError:
        raise InputError("actions must be a sequence of action names") from None
    for a in actions:
        if not isinstance(a, str):
            raise InputError(f"action names must be strings, got {a!r}")
    if len(set(actions)) != len(actions):
        dup = sorted({a for a in actions if actions.count(a) > 1})
        raise InputError(f"action names must be unique; repeated: {dup}")
    return actions



class _ModelGains:
    """One model's part of an :class:`AdaptiveObjective`: its cache, its virtual-observation stream, its estimates."""

    def __init__(self, member, cache, rng):
        self.ap = member
        self.cache = cache
        self.rng = rng
        self.rec = None  # the recognition given everything observed so far (on demand)
        self.samples_used = []  # K of every evaluation
        self.estimates = {}  # action -> its latest IGEstimate (joint rule)
        self.terms = {}  # action -> (IGEstimate, influence terms) of its latest full-K evaluation
        self.memo = {}  # the evaluations of extra draws, per set, action and draw

    def recognition(self, modalities):
        if self.rec is None:
            self.rec = self.cache(modalities)
        return self.rec

    def gain(self, action, modalities, mc, combine_rule, threshold=None) -> IGEstimate:
        rec = self.recognition(modalities)
        if combine_rule != "joint":
            value, err = self._separate_gain(rec, action, combine_rule)
            return IGEstimate(float(value), float(err), 0, 0)
        if mc is not None and mc.k_min is not None:
            est = self.ap.adaptive_gain(rec, [action], mc, threshold=threshold, random_state=self.rng)
        else:
            est, terms = self.ap._gain_terms(rec, [action], random_state=self.rng)
            self.terms[action] = (est, terms)
        self.samples_used.append(est.n_samples)
        self.estimates[action] = est
        return est

    def _separate_gain(self, rec, action, combine_rule):
        """The action's value as if its modalities were separate actions: the sum or the max of their own IGs."""
        ests = [self.ap.set_gain(rec, [], random_state=self.rng, modalities=[m]) for m in self.ap.actions[action]]
        self.samples_used.extend(e.n_samples for e in ests)
        vals = np.array([e.value for e in ests])
        ses = np.array([e.stderr for e in ests])
        if combine_rule == "sum":
            return float(vals.sum()), float(np.sqrt((ses**2).sum()))
        i = int(np.argmax(vals))
        return float(vals[i]), float(ses[i])


class AdaptiveObjective:
    """The robot's objective for :mod:`mhdp.selection`: gains given all that has been revealed, over C >= 1 models.

    Every gain is the mean of the models' gains, with standard error
    ``sqrt(sum_c se_c^2) / C`` (one model: its own estimate). Each model
    recognises the object from its own :class:`mhdp.active.RecognitionCache`
    with its own stream of virtual observations.

    Parameters
    ----------
    ap : ActivePerception
    observed : mapping or iterable of str
        Modality -> counts already observed (validated and resampled once, now);
        with ``cache``, the names of the modalities of the caches observed so far.
    reveal : mapping, callable or None
        Where the observation of a committed action comes from: a mapping
        modality -> counts (stored data, a simulation), a callable
        ``reveal(action_name, modalities) -> mapping`` (a robot controller),
        or None when the caches already hold every modality (the simulated
        protocol). Observations are validated and resampled once, on arrival,
        and revealed once for all the models.
    candidates : sequence of str, optional
        The actions to choose from (default: those yielding an unobserved modality).
    random_state : None, int, numpy.random.Generator or a sequence of them (one per model)
        The virtual observations of the IG estimates (``ap.streams``) and,
        without ``cache``, the seed of the caches of recognitions (drawn from the first stream).
    mc : AdaptiveMC, optional
        Adaptive Monte Carlo: evaluations use only as many samples as needed
        (``samples_used`` counts them); with ``max_draws > 1`` near-ties are
        refined (:meth:`settle`). Default: every evaluation uses all K.
    combine : {"joint", "sum", "max"}, default="joint"
        The value of an action that yields several modalities: their joint
        IG (the right one), or, as baselines that treat the modalities as
        separate actions, the sum or the max of their single IGs.
    cache : RecognitionCache or sequence of RecognitionCache, optional
        The object's observations and its recognitions per set of modalities,
        one cache per model (``ap.check_caches``), shared between methods so
        that the same set gives the same posterior whichever method reaches it.
    """

    adaptive = True

    def __init__(self, ap: "ActivePerception", observed, reveal, candidates=None, random_state=None,
                 mc: "AdaptiveMC | None" = None, combine: str = "joint", cache=None):
        if combine not in ("joint", "sum", "max"):
            raise InputError(f"combine must be 'joint', 'sum' or 'max', got {combine!r}")
        self.ap = ap
        rngs = ap.streams(random_state)
        if cache is None:
            caches = ap.caches(spawn_seed(rngs[0]))
            for c in caches:
                c.add(observed)
            observed = caches[0].observed
        else:
            caches = ap.check_caches(cache)
        self._models = [_ModelGains(m, c, r) for m, c, r in zip(ap.members, caches, rngs)]
        self.modalities = frozenset(observed)
        unknown = self.modalities - set(caches[0].observed)
        if unknown:
            raise InputError(f"modalities {sorted(unknown)} are not in the object's observations")
        self._reveal = reveal
        if candidates is None:
            candidates = remaining_actions(ap.actions, self.modalities)
        self.actions = tuple(candidates)
        self.mc = mc
        self.combine = combine
        self.estimates = {}  # action -> its latest estimate (the mean over the models)
        self._evaluated = {}  # action -> the estimate its latest evaluation gave (before any refinement)
        self.decisions = []  # the Decided of every refined step (mc.max_draws > 1)
        self.history = []  # actions committed

    @property
    def cache(self):
        """The first model's recognition cache."""
        return self._models[0].cache

    @property
    def caches(self) -> list:
        """Every model's recognition cache."""
        return [g.cache for g in self._models]

    @property
    def observed(self) -> dict:
        """Modality -> the (resampled) counts observed so far."""
        return {m: self.cache.observed[m] for m in self.ap.model.modalities_ if m in self.modalities}

    @property
    def recognition(self):
        """The first model's recognition given everything observed so far (categories are not aligned across models)."""
        return self._models[0].recognition(self.modalities)

    @property
    def recognitions(self) -> list:
        """Every model's recognition given everything observed so far."""
        return [g.recognition(self.modalities) for g in self._models]

    @property
    def samples_used(self) -> list:
        """K of every evaluation, of every model."""
        return [k for g in self._models for k in g.samples_used]

    def _gain(self, action: str, threshold=None):
        # a threshold on the mean settles no single model's estimate: only one model's evaluation may stop at it
        threshold = threshold if len(self._models) == 1 else None
        est = combine([g.gain(action, self.modalities, self.mc, self.combine, threshold) for g in self._models])
        if self.combine == "joint":
            self.estimates[action] = est
            self._evaluated[action] = est
        return est.value, est.stderr

    def gain_with_error(self, action: str):
        return self._gain(action)

    def gain_with_error_vs(self, action: str, threshold: float):
        """An evaluation about to be compared with ``threshold``: adaptive MC stops once that is settled."""
        if self.mc is None or self.mc.k_min is None or self.combine != "joint":
            return self._gain(action)
        return self._gain(action, threshold)

    def gain(self, action: str) -> float:
        return self.gain_with_error(action)[0]

    def settle(self, actions: Sequence[str], costs: Mapping | None = None):
        """The step's choice among ``actions`` (all just evaluated), more draws for near-ties (``mc.max_draws > 1``).

        :meth:`mhdp.active.ActivePerception.decide` on the models' caches,
        reusing draw 0's evaluations of the actions whose estimate has not been
        refined since. Returns a :class:`mhdp.decision.Decided` (its estimates
        replace the step's), or None when the objective does not refine
        decisions (no ``mc``, ``mc.max_draws == 1``, or ``combine`` other than ``"joint"``).
        """
        if self.mc is None or not self.mc.decides or self.combine != "joint" or len(actions) < 2:
            return None
        fresh = [a for a in actions if self.estimates.get(a) is self._evaluated.get(a)]
        first = [{a: g.terms[a] for a in fresh if a in g.terms and g.estimates.get(a) is g.terms[a][0]}
                 for g in self._models]
        d = self.ap.decide(self.caches, actions, self.mc, modalities=self.modalities, costs=costs, first=first,
                           memos=[g.memo for g in self._models])
        return record_decision(d, self.estimates, self._models[0].samples_used, self.decisions)

    def confidence(self) -> float:
        """The mean over the models of the probability of their posterior's top category."""
        return float(np.mean([np.max(r.posterior) for r in self.recognitions]))

    def commit(self, action: str) -> None:
        """Take ``action``: its modalities are revealed once (unless the caches hold them) and join the observed set."""
        if action not in self.ap.actions:
            raise InputError(f"unknown action {action!r}; the actions are {list(self.ap.actions)}")
        mods = self.ap.actions[action]
        missing = [m for m in mods if any(m not in g.cache.observed for g in self._models)]
        if missing:
            if self._reveal is None:
                raise InputError(f"no observation of modality {missing[0]!r} for action {action!r}")
            got = self._reveal(action, mods) if callable(self._reveal) else {m: self._reveal[m] for m in mods if m in self._reveal}
            if not isinstance(got, Mapping):
                raise InputError(f"the observation of action {action!r} must map modalities to counts")
            for m in missing:
                if m not in got:
                    raise InputError(f"the observation of action {action!r} lacks modality {m!r}")
            for g in self._models:
                g.cache.add({m: got[m] for m in missing if m not in g.cache.observed})
        self.modalities = self.modalities | frozenset(mods)
        for g in self._models:
            g.rec = None
            g.terms = {}
        self.history.append(action)


def record_decision(d, estimates: dict, samples_used: list, decisions: list):
    """Keep a :class:`mhdp.decision.Decided`: its estimates replace the step's, its extra samples are counted."""
    for a, est in d.estimates.items():
        estimates[a] = est
        if d.draws[a] > 1:  # the samples of the extra draws (the first is counted already)
            samples_used.append(est.n_samples - est.n_samples // d.draws[a])
    decisions.append(d)
    return d


class PlanObjective(SetFunctionObjective):
    """Non-adaptive planning from the observed modalities only: F(A) = IG(z; X^A | observed), over C >= 1 models.

    Every set's IG is estimated jointly from the same posterior samples of
    each model; the value of a set is the mean over the models and its
    standard error ``sqrt(sum_c se_c^2) / C`` (:attr:`errors`; one model: its
    own). With ``caches`` (the object's recognition caches, whose
    recognitions of the observed set are ``recognitions``) and ``mc`` with
    ``max_draws > 1``, the first step's choice draws more recognitions for
    near-ties (:meth:`settle`); later steps' marginal gains are unchanged.

    Parameters
    ----------
    ap : ActivePerception
    recognitions : Recognition or sequence of Recognition
        One per model: the recognitions of the observed set.
    candidates : sequence of str
    random_state : None, int or numpy.random.Generator
        The seed of each model's virtual observations is drawn from it, in model order.
    caches : RecognitionCache or sequence of RecognitionCache, optional
    mc : AdaptiveMC, optional

    Attributes
    ----------
    seeds : list of int
        The seed of the virtual observations of every set's estimate, per model
        (the same stream for every set: common random numbers).
    errors : dict
        Set -> the standard error of its estimate, for the sets evaluated.
    """

    adaptive = False

    def __init__(self, ap: "ActivePerception", recognitions, candidates: Sequence[str], random_state=None, *,
                 caches=None, mc: "AdaptiveMC | None" = None):
        rng = check_random_state(random_state)
        recs = list(recognitions) if isinstance(recognitions, (list, tuple)) else [recognitions]
        if len(recs) != ap.n_models:
            raise InputError(f"one recognition per model is needed: {ap.n_models} models, {len(recs)} recognitions")
        self.ap = ap
        self.recognitions = recs
        self.recognition = recs[0]
        self.errors = {}
        self.caches = None if caches is None else ap.check_caches(caches)
        self.mc = mc
        self._decided = [None]  # shared with copies (the dry run of the cost-aware optimizer)
        self._terms = [{} for _ in recs]
        self.seeds = [spawn_seed(rng) for _ in recs]
        members = ap.members

        def fn(subset: frozenset) -> float:
            if not subset:
                return 0.0
            ests = []
            for c, (member, rec, seed) in enumerate(zip(members, recs, self.seeds)):
                est, terms = member._gain_terms(rec, sorted(subset), random_state=seed)
                if len(subset) == 1:
                    self._terms[c][next(iter(subset))] = (est, terms)
                ests.append(IGEstimate(est.value, est.stderr, member.n_samples, 0))
            est = combine(ests)
            self.errors[subset] = est.stderr
            return est.value

        super().__init__(tuple(candidates), fn)

    def settle(self, actions: Sequence[str], costs: Mapping | None = None):
        """The first step's choice with more draws for near-ties (see :meth:`mhdp.active.ActivePerception.decide`).

        None (the highest estimate) at later steps, without ``caches``, or
        when ``mc`` does not refine decisions.
        """
        if self.caches is None or self.mc is None or not self.mc.decides or self.committed or len(actions) < 2:
            return None
        first = [{a: t[a] for a in actions if a in t} for t in self._terms]
        self._decided[0] = self.ap.decide(self.caches, actions, self.mc, modalities=frozenset(self.caches[0].observed),
                                          costs=costs, first=first)
        return self._decided[0]

    @property
    def decided(self):
        """The :class:`mhdp.decision.Decided` of the first step, or None when it was not refined."""
        return self._decided[0]

    def copy(self) -> "PlanObjective":
        """An independent copy (same committed set; values, errors and the first step's decision shared)."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        return new
