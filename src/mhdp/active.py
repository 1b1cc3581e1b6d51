"""Active perception on a fitted MHDP: information gain of actions and the simulated protocol.

This module joins three independent parts: the model (:mod:`mhdp.model`,
recognition gives posterior samples), the objective (:mod:`mhdp.infogain`,
the Monte Carlo information gain of a set of modalities) and the optimizers
(:mod:`mhdp.selection`). An *action* is a name mapped to the modalities it
yields (one modality each in the paper).

* :class:`ActivePerception` computes the IG of candidate actions for one
  object from its observed modalities, sharing one set of posterior samples
  across all candidates of a decision.
* :class:`AdaptiveObjective` is the robot's loop for the optimizers: after an
  action is committed its real observation is revealed (from stored data or
  a callback), the posterior is updated, and later gains are conditioned on it.
* :func:`evaluate` runs the simulated protocol of sections 5 and 6 of the
  paper on a test set: KL divergence to the full-information posterior and
  recognition accuracy after every step, for greedy, lazy greedy, random and
  the brute-force best / worst / average over all orders.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Mapping, Sequence

import numpy as np

from . import selection as _sel
from ._validation import check_random_state, spawn_seed
from .errors import InputError
from .infogain import IGEstimate, information_gain

__all__ = [
    "ActivePerception",
    "AdaptiveMC",
    "AdaptiveObjective",
    "PlanObjective",
    "kl_divergence",
    "plan",
    "evaluate",
    "default_actions",
    "EVAL_METHODS",
]

EVAL_METHODS = ("greedy", "lazy", "random", "best", "worst", "average")
_KL_FLOOR = 1e-10


def default_actions(modalities: Sequence[str]) -> dict:
    """One action per modality, named after it (the paper's setting)."""
    return {m: (m,) for m in modalities}


def kl_divergence(p, q, floor: float = _KL_FLOOR) -> float:
    """KL(p || q) in nats between two category distributions.

    Both are floored at ``floor`` and renormalised, so that a category with
    no posterior mass in ``q`` gives a large but finite value.
    """
    p = np.maximum(np.asarray(p, dtype=np.float64), floor)
    q = np.maximum(np.asarray(q, dtype=np.float64), floor)
    p = p / p.sum()
    q = q / q.sum()
    return float(np.sum(p * (np.log(p) - np.log(q))))


def _check_actions(actions, modalities) -> dict:
    if actions is None:
        return default_actions(modalities)
    if isinstance(actions, Mapping) and not actions:
        return default_actions(modalities)
    out = {}
    for name, mods in dict(actions).items():
        mods = (mods,) if isinstance(mods, str) else tuple(mods)
        if not mods:
            raise InputError(f"action {name!r} yields no modality")
        for m in mods:
            if m not in modalities:
                raise InputError(f"action {name!r} yields unknown modality {m!r}; the model has {list(modalities)}")
        out[str(name)] = mods
    return out


@dataclasses.dataclass(frozen=True)
class AdaptiveMC:
    """Adaptive Monte Carlo: how many posterior samples an IG evaluation uses.

    An evaluation starts on the first ``k_min`` samples (taken evenly from
    every chain) and doubles them until its standard error is at most
    ``target_se`` nats, or, when its result is about to be compared with a
    known value (the best gain so far, or the next bound of lazy greedy),
    until the comparison is settled: the value lies more than ``z`` standard
    errors from it. It never uses more than the recognition's K samples.
    """

    target_se: float = 0.02
    k_min: int = 500
    z: float = 2.0

    def __post_init__(self):
        if not (self.target_se > 0 and self.k_min >= 2 and self.z > 0):
            raise InputError(f"adaptive Monte Carlo needs target_se > 0, k_min >= 2 and z > 0, got {self}")


class ActivePerception:
    """Information gain of actions for new objects, on a fitted :class:`~mhdp.model.MHDP`.

    Parameters
    ----------
    model : MHDP
        A fitted model.
    actions : dict, optional
        Action name -> modalities it yields. Default: the model's
        ``actions_`` (from the data's ``modalities.toml``), else one action
        per modality.
    n_samples : int, default=5000
        K, the posterior samples used by the Monte Carlo estimator (the paper
        uses 5,000).
    burn_in : int, default=100
        Recognition sweeps discarded per chain.
    n_chains : int, default=4
        Independent recognition chains the K samples are split over (they run
        in parallel; more chains lower the autocorrelation of the samples,
        which is the main source of error of the IG estimate). When K is not
        a multiple, the largest divisor of K below it is used.
    random_state : None, int or numpy.random.Generator
    """

    def __init__(self, model, actions=None, n_samples: int = 5000, burn_in: int = 100, n_chains: int = 4, random_state=None):
        model._check_fitted()
        self.model = model
        if actions is None:
            actions = getattr(model, "actions_", None)
        self.actions = _check_actions(actions, model.modalities_)
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 2:
            raise InputError(f"n_samples must be an integer >= 2, got {n_samples!r}")
        if isinstance(n_chains, bool) or not isinstance(n_chains, (int, np.integer)) or n_chains < 1:
            raise InputError(f"n_chains must be a positive integer, got {n_chains!r}")
        self.n_samples = int(n_samples)
        self.burn_in = int(burn_in)
        # the samples are split evenly: the largest chain count <= n_chains that divides K
        self.n_chains = math.gcd(int(n_samples), int(n_chains))
        self.rng = check_random_state(random_state)

    def prepare(self, observation: Mapping, random_state=None) -> dict:
        """Validate an observation and resample it once to the model's N^m (see :meth:`MHDP.prepare_observation`)."""
        rng = self.rng if random_state is None else check_random_state(random_state)
        return self.model.prepare_observation(observation, rng)

    def recognize(self, observation: Mapping, modalities=None, random_state=None, prepared: bool = False):
        """Posterior samples of an object from the given modalities of ``observation``.

        With ``prepared=True`` the observation was already resampled by
        :meth:`prepare` and is used as it is.
        """
        obs = observation if modalities is None else {m: observation[m] for m in modalities}
        rng = self.rng if random_state is None else check_random_state(random_state)
        return self.model.recognize(obs, self.n_samples, burn_in=self.burn_in, n_chains=self.n_chains, random_state=rng,
                                    resample=not prepared)

    def recognize_many(self, observations: Sequence[Mapping], random_state=None, prepared: bool = False):
        """:meth:`recognize` for several observations at once (chains in parallel)."""
        rng = self.rng if random_state is None else check_random_state(random_state)
        return self.model.recognize_batch(list(observations), self.n_samples, burn_in=self.burn_in, n_chains=self.n_chains,
                                          random_state=rng, resample=not prepared)

    def modalities_of(self, actions: Sequence[str]) -> tuple:
        """The union of the modalities the given actions yield, in model order."""
        mods = set()
        for a in actions:
            if a not in self.actions:
                raise InputError(f"unknown action {a!r}; the actions are {list(self.actions)}")
            mods.update(self.actions[a])
        return tuple(m for m in self.model.modalities_ if m in mods)

    def set_gain(self, recognition, actions: Sequence[str], random_state=None, n_samples: int | None = None,
                 modalities: Sequence[str] | None = None) -> IGEstimate:
        """IG(z; X^A | observed) of the set of actions ``A`` from a recognition's posterior samples.

        The joint IG of every modality the actions yield (conditionally
        independent given the category distribution). With ``n_samples``
        about ``n_samples`` evenly spaced samples are used. ``modalities``
        adds modalities to those of the actions.
        """
        mods = self.modalities_of(actions)
        if modalities:
            extra = set(modalities)
            for m in extra:
                if m not in self.model.emissions_:
                    raise InputError(f"unknown modality {m!r}; the model has {list(self.model.modalities_)}")
            mods = tuple(m for m in self.model.modalities_ if m in extra or m in mods)
        if not mods:
            return IGEstimate(0.0, 0.0, 0, 0)
        rng = self.rng if random_state is None else check_random_state(random_state)
        em = [self.model.emissions_[m] for m in mods]
        counts = [self.model.n_features(m) for m in mods]
        # batch means over five batches per chain: long enough for the chains' autocorrelation
        return information_gain(_chain_prefix(recognition, n_samples), em, counts, n_samples=None, random_state=rng,
                                n_batches=5 * recognition.n_chains)

    def adaptive_gain(self, recognition, actions: Sequence[str], mc: AdaptiveMC, threshold: float | None = None,
                      random_state=None) -> IGEstimate:
        """IG of a set of actions with as few posterior samples as the target error allows (see :class:`AdaptiveMC`)."""
        rng = self.rng if random_state is None else check_random_state(random_state)
        total = recognition.samples.shape[0]
        k = min(max(mc.k_min, recognition.n_chains), total)
        while True:
            est = self.set_gain(recognition, actions, random_state=rng, n_samples=k)
            if k >= total or est.stderr <= mc.target_se:
                return est
            if threshold is not None and abs(est.value - threshold) > mc.z * est.stderr:
                return est
            k = min(2 * k, total)

    def gains(self, observation: Mapping, candidates: Sequence[str] | None = None, random_state=None) -> dict:
        """IG of each candidate action given the observed modalities of ``observation``.

        One recognition is shared by all candidates. Candidates default to
        the actions that yield a modality not yet observed.
        """
        rng = self.rng if random_state is None else check_random_state(random_state)
        rec = self.recognize(self.prepare(observation, rng), random_state=rng, prepared=True)
        if candidates is None:
            candidates = [a for a, ms in self.actions.items() if not set(ms) <= set(observation)]
        return {a: self.set_gain(rec, [a], random_state=rng) for a in candidates}


def _chain_prefix(recognition, n_samples):
    """About ``n_samples`` of the posterior samples, evenly spaced along every chain (in chain order).

    Spacing them out (rather than taking the first ones) keeps a subset as
    close to the whole set as the chains' autocorrelation allows.
    """
    smp = recognition.samples
    if n_samples is None or n_samples >= smp.shape[0]:
        return smp
    stride = max(1, smp.shape[0] // max(int(n_samples), 1))
    return smp[::stride]


class AdaptiveObjective:
    """The robot's objective for :mod:`mhdp.selection`: gains given all that has been revealed.

    Parameters
    ----------
    ap : ActivePerception
    observed : mapping
        Modality -> counts already observed.
    reveal : mapping or callable
        Where the observation of a committed action comes from: a mapping
        modality -> counts (stored data, a simulation), or a callable
        ``reveal(action_name, modalities) -> mapping`` (a robot controller).
    candidates : sequence of str, optional
        The actions to choose from (default: those yielding an unobserved modality).
    random_state : None, int or numpy.random.Generator
    recognize : callable, optional
        ``recognize(frozenset_of_modalities) -> Recognition`` to share
        recognitions between methods (a cache); default: recognise afresh.
    prepared : bool, default=False
        With ``recognize``: the observations are already resampled (as a
        :class:`RecognitionCache` holds them).
    mc : AdaptiveMC, optional
        Adaptive Monte Carlo: evaluations use only as many samples as needed
        (``samples_used`` counts them). Default: every evaluation uses all K.
    combine : {"joint", "sum", "max"}, default="joint"
        The value of an action that yields several modalities: their joint
        IG (the right one), or, as baselines that treat the modalities as
        separate actions, the sum or the max of their single IGs.
    """

    adaptive = True

    def __init__(self, ap: ActivePerception, observed: Mapping, reveal, candidates=None, random_state=None, recognize=None,
                 prepared: bool = False, mc: AdaptiveMC | None = None, combine: str = "joint"):
        self.ap = ap
        self.rng = check_random_state(random_state)
        self._prepared = bool(prepared)
        # observations are resampled once, when they arrive
        self.observed = dict(observed) if self._prepared else ap.prepare(observed, self.rng)
        self._reveal = reveal
        if candidates is None:
            candidates = [a for a, ms in ap.actions.items() if not set(ms) <= set(self.observed)]
        self.actions = tuple(candidates)
        self._recognize = recognize
        self._rec = None
        self.mc = mc
        if combine not in ("joint", "sum", "max"):
            raise InputError(f"combine must be 'joint', 'sum' or 'max', got {combine!r}")
        self.combine = combine
        self.samples_used = []  # K of every evaluation
        self.history = []  # actions committed

    @property
    def recognition(self):
        """The recognition given everything observed so far (computed on demand)."""
        if self._rec is None:
            if self._recognize is not None:
                self._rec = self._recognize(frozenset(self.observed))
            else:
                self._rec = self.ap.recognize(self.observed, random_state=self.rng, prepared=True)
        return self._rec

    def gain_with_error(self, action: str):
        if self.combine != "joint":
            return self._separate_gain(action)
        if self.mc is not None:
            est = self.ap.adaptive_gain(self.recognition, [action], self.mc, random_state=self.rng)
        else:
            est = self.ap.set_gain(self.recognition, [action], random_state=self.rng)
        self.samples_used.append(est.n_samples)
        return est.value, est.stderr

    def _separate_gain(self, action: str):
        """The action's value as if its modalities were separate actions: the sum or the max of their own IGs."""
        ests = [self.ap.set_gain(self.recognition, [], random_state=self.rng, modalities=[m]) for m in self.ap.actions[action]]
        self.samples_used.extend(e.n_samples for e in ests)
        vals = np.array([e.value for e in ests])
        ses = np.array([e.stderr for e in ests])
        if self.combine == "sum":
            return float(vals.sum()), float(np.sqrt((ses**2).sum()))
        i = int(np.argmax(vals))
        return float(vals[i]), float(ses[i])

    def gain_with_error_vs(self, action: str, threshold: float):
        """An evaluation about to be compared with ``threshold``: adaptive MC stops once that is settled."""
        if self.mc is None or self.combine != "joint":
            return self.gain_with_error(action)
        est = self.ap.adaptive_gain(self.recognition, [action], self.mc, threshold=threshold, random_state=self.rng)
        self.samples_used.append(est.n_samples)
        return est.value, est.stderr

    def gain(self, action: str) -> float:
        return self.gain_with_error(action)[0]

    def confidence(self) -> float:
        """Probability of the posterior's top category."""
        return float(np.max(self.recognition.posterior))

    def commit(self, action: str) -> None:
        mods = self.ap.actions[action]
        if callable(self._reveal):
            got = self._reveal(action, mods)
        else:
            got = {m: self._reveal[m] for m in mods}
        for m in mods:
            if m not in got:
                raise InputError(f"the observation of action {action!r} lacks modality {m!r}")
        got = {m: got[m] for m in mods}
        self.observed.update(got if self._prepared else self.ap.model.prepare_observation(got, self.rng))
        self._rec = None
        self.history.append(action)


class PlanObjective(_sel.SetFunctionObjective):
    """Non-adaptive planning from the observed modalities only: F(A) = IG(z; X^A | observed).

    Every set's IG is estimated jointly from the same posterior samples.
    """

    adaptive = False

    def __init__(self, ap: ActivePerception, recognition, candidates: Sequence[str], random_state=None):
        rng = check_random_state(random_state)
        self.ap = ap
        self.recognition = recognition
        self.errors = {}
        seed = spawn_seed(rng)

        def fn(subset: frozenset) -> float:
            if not subset:
                return 0.0
            # the same virtual-observation stream for every set: common random numbers
            est = ap.set_gain(recognition, sorted(subset), random_state=seed)
            self.errors[subset] = est.stderr
            return est.value

        super().__init__(tuple(candidates), fn)


def plan(ap: ActivePerception, observation: Mapping, budget: int = 1, method: str = "lazy", random_state=None, **options):
    """Choose the next ``budget`` actions from the observed modalities only (no observation revealed).

    Returns the :class:`~mhdp.selection.SelectionResult` and the IG of every
    candidate action on its own (an :class:`~mhdp.infogain.IGEstimate` each).
    """
    rng = check_random_state(random_state)
    rec = ap.recognize(ap.prepare(observation, rng), random_state=rng, prepared=True)
    candidates = [a for a, ms in ap.actions.items() if not set(ms) <= set(observation)]
    if not candidates:
        raise InputError("every action's modalities are observed already: nothing to plan")
    obj = PlanObjective(ap, rec, candidates, random_state=rng)
    single = {}
    for a in candidates:
        value = obj.value([a])
        single[a] = IGEstimate(value, obj.errors[frozenset([a])], ap.n_samples, 0)
    res = _sel.select(obj, method, budget, random_state=rng, **options)
    return res, single, rec


# ---------------------------------------------------------------------------
# The simulated protocol
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class RecognitionCache:
    """Recognitions of one object per observed set of modalities.

    Every set gets its own seed, so the same set gives the same posterior
    whichever method reaches it (paired comparisons between methods).
    """

    ap: ActivePerception
    observation: Mapping
    seed: int
    recs: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        # the object's histograms are resampled once, then shared by every subset
        self.full = self.ap.prepare(self.observation, np.random.default_rng([self.seed, 0]))

    def __call__(self, mods: frozenset):
        key = frozenset(mods)
        if key not in self.recs:
            # a seed per set: the same set gives the same posterior whichever method reaches it
            sub = {m: self.full[m] for m in self.ap.model.modalities_ if m in key}
            rng = np.random.default_rng([self.seed, 1 + _set_code(self.ap.model.modalities_, key)])
            self.recs[key] = self.ap.recognize(sub, random_state=rng, prepared=True)
        return self.recs[key]


def _set_code(modalities, key) -> int:
    return int(sum(1 << i for i, m in enumerate(modalities) if m in key))


def _reference_categories(model, test, reference):
    """Reference category per test object: the training twin's category, or via labels."""
    if reference is not None and not isinstance(reference, str):
        ref = np.asarray(reference, dtype=np.int64)
        if ref.shape != (test.n_objects,):
            raise InputError(f"reference must hold one category per test object ({test.n_objects})")
        return ref
    ids = list(model.object_ids_)
    if reference in (None, "twin"):
        if all(o in ids for o in test.object_ids):
            return np.array([model.training_argmax_[ids.index(o)] for o in test.object_ids])
        if test.n_objects == len(ids):
            return model.training_argmax_.copy()
        if reference == "twin":
            raise InputError("reference 'twin' needs test objects with the training objects' ids")
    if test.labels is None:
        raise InputError("no reference: the test objects have neither training twins nor labels")
    raise InputError("reference by labels needs training labels; pass reference categories explicitly")


def evaluate(
    model,
    test,
    initial: Sequence[str],
    methods: Sequence[str] = ("greedy", "lazy", "random"),
    *,
    actions=None,
    n_samples: int = 5000,
    n_chains: int = 4,
    burn_in: int = 100,
    seeds: int = 1,
    random_state=0,
    reference=None,
    objects=None,
    costs=None,
    time_budget=None,
    stop_gain_below=None,
    stop_confidence_above=None,
    caches=None,
    mc: AdaptiveMC | None = None,
    combine: str = "joint",
    progress: bool = False,
) -> dict:
    """The simulated active-perception protocol of sections 5 and 6 of the paper.

    For every test object: start from the ``initial`` modalities, reveal the
    modalities of each action as each method chooses it, and record after
    every step the KL divergence KL(P(k | X^M) || P(k | X^observed)) to the
    full-information posterior, whether the argmax category matches the
    reference, and the number of IG evaluations.

    Methods: ``greedy`` (Algorithm 1), ``lazy`` (Algorithm 2, Minoux),
    ``random``, and the exhaustive baselines over all sets of actions:
    ``best`` / ``worst`` (the set of each size with the lowest / highest KL,
    chosen after the fact) and ``average`` (the mean over all orders, which
    equals the mean over all sets of each size).

    Returns
    -------
    dict
        JSON-ready: per method ``kl`` (mean over objects per step, step 0 =
        initial only), ``kl_per_object``, ``accuracy`` per step,
        ``sequences``, ``ig_evaluations`` (``mean``, ``sd``, ``per_object``),
        and with costs ``time`` (mean time spent per step). For the first seed
    also ``gains`` (per object, the IG values seen at each step) and
    ``posteriors`` (per object, the posterior after each step).

    ``caches`` (one :class:`RecognitionCache` per evaluated object) lets a
    caller share the first seed's recognitions with other analyses.
    """
    rng = check_random_state(random_state)
    model._check_fitted()
    for m in methods:
        if m not in EVAL_METHODS:
            raise InputError(f"unknown method {m!r}; choose from {', '.join(EVAL_METHODS)}")
    initial = tuple(initial)
    for m in initial:
        if m not in model.modalities_:
            raise InputError(f"--initial: unknown modality {m!r}; the model has {list(model.modalities_)}")
    ap = ActivePerception(model, actions, n_samples=n_samples, burn_in=burn_in, n_chains=n_chains, random_state=rng)
    cand = [a for a, ms in ap.actions.items() if not set(ms) <= set(initial)]
    n_steps = len(cand)
    exhaustive = [m for m in methods if m in ("best", "worst", "average")]
    if exhaustive and n_steps > 12:
        raise InputError(f"best/worst/average enumerate all 2^{n_steps} sets of actions: too many; leave them out")
    ref = _reference_categories(model, test, reference)
    idx = list(range(test.n_objects)) if objects is None else list(objects)
    C = model.n_categories_
    out = {m: {"kl_per_seed": [], "acc_per_seed": [], "sequences": [], "ig_evaluations_per_object": [], "time_per_seed": [],
               "gains": [], "posteriors": [], "samples": []} for m in methods}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=seeds * len(idx) * len(methods), desc="evaluate", unit="run", leave=False, disable=None)
    full_post_all = []
    for s in range(seeds):
        seed_s = spawn_seed(rng)
        kl_s = {m: np.full((len(idx), n_steps + 1), np.nan) for m in methods}
        acc_s = {m: np.full((len(idx), n_steps + 1), np.nan) for m in methods}
        time_s = {m: np.full((len(idx), n_steps + 1), np.nan) for m in methods}
        fulls = []
        for oi, j in enumerate(idx):
            full_obs = test.observation(j)
            present = {m for m in model.modalities_ if full_obs[m].sum() > 0}
            cache = caches[oi] if caches is not None and s == 0 else RecognitionCache(ap, full_obs, seed=seed_s + j)
            all_mods = frozenset(present)
            p_full = cache(all_mods).posterior
            fulls.append(p_full.tolist())

            def score(mods: frozenset) -> float:
                return kl_divergence(p_full, cache(mods).posterior)

            def correct(mods: frozenset) -> float:
                return float(np.argmax(cache(mods).posterior) == ref[j])

            init_set = frozenset(initial)

            def after(actions_taken):
                return init_set | frozenset(ap.modalities_of(actions_taken))

            for meth in methods:
                if meth in ("greedy", "lazy", "random"):
                    obj = AdaptiveObjective(ap, {m: cache.full[m] for m in initial}, cache.full, candidates=cand,
                                            random_state=np.random.default_rng([seed_s, j, 17]), recognize=cache, prepared=True,
                                            mc=mc, combine=combine)
                    res = _sel.select(obj, meth, None, costs=costs, time_budget=time_budget, stop_gain_below=stop_gain_below,
                                      stop_confidence_above=stop_confidence_above,
                                      random_state=np.random.default_rng([seed_s, j, 29]))
                    seq = list(res.sequence)
                    out[meth]["ig_evaluations_per_object"].append(res.n_evaluations)
                    out[meth]["samples"].append(int(sum(obj.samples_used)))
                    out[meth]["sequences"].append(seq)
                    taken = []
                    spent = 0.0
                    posts = []
                    for step in range(n_steps + 1):
                        if step > 0 and step <= len(seq):
                            taken.append(seq[step - 1])
                            spent += costs[seq[step - 1]] if costs else 1.0
                        mods = after(taken)
                        kl_s[meth][oi, step] = score(mods)
                        acc_s[meth][oi, step] = correct(mods)
                        time_s[meth][oi, step] = spent
                        posts.append(cache(mods).posterior.tolist())
                    if s == 0:
                        out[meth]["gains"].append([{a: float(v) for a, v in g.items()} for g in res.gains])
                        out[meth]["posteriors"].append(posts)
                else:
                    bf = _sel.brute_force(lambda A: score(after(A)), cand)
                    if meth == "average":
                        kl_s[meth][oi] = bf.average
                        acc_s[meth][oi] = [np.mean([correct(after(c)) for c in _combos(cand, L)]) for L in range(n_steps + 1)]
                        out[meth]["sequences"].append(None)
                    else:
                        sets = bf.best_sets if meth == "best" else bf.worst_sets
                        kl_s[meth][oi] = bf.best if meth == "best" else bf.worst
                        acc_s[meth][oi] = [correct(after(A)) for A in sets]
                        out[meth]["sequences"].append([sorted(A) for A in sets])
                    out[meth]["ig_evaluations_per_object"].append(0)
                if bar is not None:
                    bar.update(1)
        full_post_all.append(fulls)
        for m in methods:
            out[m]["kl_per_seed"].append(kl_s[m])
            out[m]["acc_per_seed"].append(acc_s[m])
            out[m]["time_per_seed"].append(time_s[m])
    if bar is not None:
        bar.close()
    result = {"methods": list(methods), "initial": list(initial), "candidates": cand, "n_samples": n_samples,
              "seeds": seeds, "objects": [test.object_ids[j] for j in idx], "reference": ref[idx].tolist(),
              "n_categories": C, "full_posterior": full_post_all[0]}
    for m in methods:
        kl = np.stack(out[m]["kl_per_seed"])  # (seeds, objects, steps)
        acc = np.stack(out[m]["acc_per_seed"])
        ev = np.asarray(out[m]["ig_evaluations_per_object"], dtype=np.float64)
        entry = {
            "kl": np.nanmean(kl, axis=(0, 1)).tolist(),
            "kl_sd_over_seeds": np.nanmean(kl, axis=1).std(axis=0).tolist() if seeds > 1 else None,
            "kl_per_object": np.nanmean(kl, axis=0).tolist(),
            "accuracy": np.nanmean(acc, axis=(0, 1)).tolist(),
            "recognized_per_step": np.nanmean(acc.sum(axis=1), axis=0).tolist(),
            "sequences": out[m]["sequences"],
            "gains": out[m]["gains"],
            "posteriors": out[m]["posteriors"],
            "ig_evaluations": {"mean": float(ev.mean()) if ev.size else 0.0, "sd": float(ev.std(ddof=1)) if ev.size > 1 else 0.0,
                               "per_object": ev.tolist()},
        }
        entry["accuracy_per_object"] = np.nanmean(acc, axis=0).tolist()
        if out[m]["samples"]:
            entry["ig_samples_per_object"] = float(np.mean(out[m]["samples"]))
        if costs and m in ("greedy", "lazy", "random"):
            tm = np.stack(out[m]["time_per_seed"])
            entry["time"] = np.nanmean(tm, axis=(0, 1)).tolist()
            entry["vs_time"] = _curves_vs_time(tm, kl, acc, costs, cand)
        if m == "greedy":
            entry["stopping"] = stopping_analysis(entry, kl[0], acc[0], costs=costs)
        result[m] = entry
    return result


def compare_adaptive_mc(model, test, initial, methods=("greedy", "lazy"), mc: AdaptiveMC | None = None, *, actions=None,
                        n_samples: int = 5000, n_chains: int = 4, objects=None, random_state=0, progress: bool = False) -> dict:
    """Adaptive Monte Carlo against fixed K, decision by decision, on the states of the fixed-K runs.

    For every object, the fixed-K run of each method is replayed; at every
    step, from the same recognition (same posterior samples), the decision is
    taken again (a) with adaptive Monte Carlo and (b) with fixed K but a
    different stream of virtual observations, and (c) with fixed K on a new
    recognition chain (how often fixed K agrees with itself). Returns the shares of decisions that agree with the fixed-K
    choice, the IG evaluation time of each, and the samples used.
    """
    import time as _time

    mc = mc or AdaptiveMC()
    rng = check_random_state(random_state)
    ap = ActivePerception(model, actions, n_samples=n_samples, n_chains=n_chains, random_state=rng)
    cand = [a for a, ms in ap.actions.items() if not set(ms) <= set(initial)]
    idx = list(range(test.n_objects)) if objects is None else list(objects)
    seed = spawn_seed(rng)
    out = {}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(idx) * len(methods), desc="adaptive MC vs fixed K", leave=False, disable=None)
    for meth in methods:
        agree_mc = agree_fixed = agree_chain = within_mc = n_dec = 0
        regret_fixed, regret_mc = [], []
        t_fixed = t_mc = t_rec = 0.0
        k_used = []
        for j in idx:
            cache = RecognitionCache(ap, test.observation(j), seed=seed + j)
            remaining = list(cand)
            for step in range(len(cand) - 1):  # the last action is no decision
                key = frozenset(initial) | frozenset(ap.modalities_of([a for a in cand if a not in remaining]))
                t0 = _time.perf_counter()
                cache(key)
                t_rec += _time.perf_counter() - t0
                sub = {m: cache.full[m] for m in key}

                def decide(rs, mc_=None):
                    obj = AdaptiveObjective(ap, sub, cache.full, candidates=remaining, random_state=rs, recognize=cache,
                                            prepared=True, mc=mc_)
                    t1 = _time.perf_counter()
                    res = _sel.select(obj, "greedy" if meth == "greedy" else "lazy", 1, evaluate_last=True)
                    return res.sequence[0], _time.perf_counter() - t1, obj.samples_used

                ref, dt, _ = decide(np.random.default_rng([seed, j, step, 1]))
                t_fixed += dt
                again, _, _ = decide(np.random.default_rng([seed, j, step, 2]))
                # fixed K with a new recognition chain: how much the chain alone moves the decision
                fresh = ap.recognize(sub, random_state=np.random.default_rng([seed, j, step, 4]), prepared=True)
                obj = AdaptiveObjective(ap, sub, cache.full, candidates=remaining, random_state=np.random.default_rng([seed, j, step, 5]),
                                        recognize=lambda _key, _r=fresh: _r, prepared=True)
                agree_chain += _sel.select(obj, "greedy" if meth == "greedy" else "lazy", 1, evaluate_last=True).sequence[0] == ref
                choice, dt, used = decide(np.random.default_rng([seed, j, step, 3]), mc)
                t_mc += dt
                k_used.extend(used)
                agree_fixed += again == ref
                agree_mc += choice == ref
                # near-ties: an independent K-sample evaluation of every candidate scores both choices
                rrs = np.random.default_rng([seed, j, step, 6])
                vals = {a: ap.set_gain(cache(key), [a], random_state=rrs) for a in remaining}
                best = max(v.value for v in vals.values())
                regret_fixed.append(best - vals[ref].value)
                regret_mc.append(best - vals[choice].value)
                within_mc += (best - vals[choice].value) <= 2 * vals[choice].stderr
                n_dec += 1
                remaining.remove(ref)
            if bar is not None:
                bar.update(1)
        out[meth] = {"decisions": n_dec, "share_same_as_fixed": agree_mc / max(n_dec, 1),
                     "share_fixed_rerun_same": agree_fixed / max(n_dec, 1),
                     "share_fixed_new_chain_same": agree_chain / max(n_dec, 1),
                     "regret_fixed": float(np.mean(regret_fixed)) if regret_fixed else 0.0,
                     "regret_adaptive": float(np.mean(regret_mc)) if regret_mc else 0.0,
                     "share_adaptive_within_2se_of_best": within_mc / max(n_dec, 1),
                     "ig_seconds_fixed": t_fixed, "ig_seconds_adaptive": t_mc, "time_ratio": t_mc / max(t_fixed, 1e-12),
                     "recognition_seconds": t_rec, "mean_samples_per_evaluation": float(np.mean(k_used)) if k_used else 0.0}
    if bar is not None:
        bar.close()
    return {"n_samples": n_samples, "mc": dataclasses.asdict(mc), "initial": list(initial), "objects": [test.object_ids[j] for j in idx],
            **out}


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
        idx = np.maximum((np.nan_to_num(t, nan=np.inf) <= g + 1e-9).sum(axis=1) - 1, 0)
        kl_t.append(float(np.mean(k[np.arange(k.shape[0]), idx])))
        acc_t.append(float(np.mean(a[np.arange(a.shape[0]), idx])))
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


def _combos(actions, L):
    import itertools

    return itertools.combinations(actions, L)


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------


def _actions_arg(text, model):
    if not text:
        return None
    acts = {}
    for part in text.split(";"):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise InputError(f"--actions: expected name=mod+mod;name=mod, got {part!r}")
        name, mods = part.split("=", 1)
        acts[name.strip()] = tuple(m.strip() for m in mods.split("+") if m.strip())
    return acts


def add_cli_commands(sub, cmd_plan, cmd_evaluate):
    """Register ``mhdp plan`` and ``mhdp evaluate``."""
    p = sub.add_parser("plan", help="the next action(s) by information gain, from the observed modalities")
    p.add_argument("model")
    p.add_argument("objects", nargs="+", metavar="OBJECT", help="histogram files <name>_<modality>.csv or a directory")
    p.add_argument("--observed", required=True, help="modalities already observed: v or v,h")
    p.add_argument("--budget", type=int, default=1, help="number of actions to plan (default 1)")
    p.add_argument("--method", default="lazy", choices=sorted(_sel.OPTIMIZERS), help="optimizer (default lazy)")
    p.add_argument("--samples", type=int, default=5000, help="Monte Carlo samples K (default 5000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--actions", default=None, help="actions yielding several modalities: shake=as+h;hit=ah")
    _cost_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plan)

    e = sub.add_parser("evaluate", help="the simulated active-perception protocol on a test set")
    e.add_argument("model")
    e.add_argument("testdata", help="test dataset directory (e.g. the authors' test/ folder)")
    e.add_argument("--initial", required=True, help="modalities observed at the start: v")
    e.add_argument("--methods", default="greedy,lazy,random", help=f"comma list of {','.join(EVAL_METHODS)}")
    e.add_argument("--samples", type=int, default=5000, help="Monte Carlo samples K (default 5000)")
    e.add_argument("--seeds", type=int, default=1, help="repeat the protocol with this many seeds")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--actions", default=None, help="actions yielding several modalities: shake=as+h;hit=ah")
    _cost_options(e)
    e.add_argument("--adaptive-mc", type=float, default=None, metavar="SE",
                   help="adaptive Monte Carlo: refine each IG only to this standard error (nats) or until its comparison is settled")
    e.add_argument("--json", dest="json_out", default=None, metavar="OUT", help="write the results as JSON to OUT")
    e.add_argument("-q", "--quiet", action="store_true")
    e.set_defaults(func=cmd_evaluate)


def _cost_options(p):
    p.add_argument("--costs", default=None, help="seconds each action takes: v=5,as=30,ah=30,h=40 (cost-benefit selection)")
    p.add_argument("--time-budget", type=float, default=None, help="seconds available for the actions")
    p.add_argument("--stop-gain", type=float, default=None, help="stop when the best remaining IG is below this (nats)")
    p.add_argument("--stop-confidence", type=float, default=None, help="stop when the top category's probability exceeds this")


def _cost_args(args, actions) -> dict:
    from .cli import _kv_list

    costs = _kv_list(args.costs, float, "--costs") or None
    if costs is not None:
        unknown = [a for a in costs if a not in actions]
        if unknown:
            raise InputError(f"--costs: unknown action {unknown[0]!r}; the actions are {list(actions)}")
    if args.time_budget is not None and args.time_budget < 0:
        raise InputError("--time-budget must be >= 0")
    if args.stop_confidence is not None and not 0 < args.stop_confidence <= 1:
        raise InputError("--stop-confidence must be in (0, 1]")
    return {"costs": costs, "time_budget": args.time_budget, "stop_gain_below": args.stop_gain,
            "stop_confidence_above": args.stop_confidence}


def _full_costs(costs, candidates):
    if costs is None:
        return None
    missing = [a for a in candidates if a not in costs]
    if missing:
        raise InputError(f"--costs: no cost given for action {missing[0]!r}")
    return {a: costs[a] for a in candidates}


def plan_cli(args) -> int:
    from .data import load_object
    from .model import MHDP

    model = MHDP.load(args.model)
    name, obs = load_object(args.objects, dims=model.dims_)
    observed = [m.strip() for m in args.observed.split(",") if m.strip()]
    for m in observed:
        if m not in model.dims_:
            raise InputError(f"--observed: unknown modality {m!r}; the model has {list(model.modalities_)}")
        if m not in obs:
            raise InputError(f"--observed: object {name!r} has no {m!r} histogram")
    if args.budget < 1:
        raise InputError("--budget must be at least 1")
    ap = ActivePerception(model, _actions_arg(args.actions, model), n_samples=_samples(args.samples), random_state=args.seed)
    opts = _cost_args(args, ap.actions)
    cand = [a for a, ms in ap.actions.items() if not set(ms) <= set(observed)]
    opts["costs"] = _full_costs(opts["costs"], cand)
    budget = None if opts["time_budget"] is not None else args.budget
    if opts["stop_confidence_above"] is not None:
        raise InputError("--stop-confidence needs observations revealed as actions are taken: use it with mhdp evaluate")
    res, single, rec = plan(ap, {m: obs[m] for m in observed}, budget=budget, method=args.method, random_state=args.seed, **opts)
    doc = {
        "object": name,
        "observed": observed,
        "method": args.method,
        "plan": list(res.sequence),
        "gains": [float(g) for g in res.chosen_gains],
        "information_gain": {a: {"value": e.value, "stderr": e.stderr} for a, e in single.items()},
        "ig_evaluations": res.n_evaluations,
        "stopped_by": res.stopped_by,
        "cost_spent": res.cost_spent,
        "posterior": rec.posterior.tolist(),
    }
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        cat = "new (not yet seen)" if rec.argmax == model.n_categories_ else rec.argmax
        print(f"{name}: observed {','.join(observed)}; category {cat} (p = {rec.posterior.max():.3f})")
        for a, e in sorted(single.items(), key=lambda kv: -kv[1].value):
            print(f"  IG({a}) = {e.value:.4f} ± {e.stderr:.4f} nats")
        print(f"next: {' -> '.join(res.sequence)}  ({args.method}, {res.n_evaluations} IG evaluations)")
    return 0


def _samples(k):
    if k < 4 or k % 4:
        raise InputError(f"--samples must be a positive multiple of 4 (the chains), got {k}")
    return k


def evaluate_cli(args) -> int:
    from .data import load_dataset
    from .model import MHDP

    model = MHDP.load(args.model)
    test = load_dataset(args.testdata, split="test")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    initial = [m.strip() for m in args.initial.split(",") if m.strip()]
    if args.seeds < 1:
        raise InputError("--seeds must be at least 1")
    actions = _actions_arg(args.actions, model) or model.actions_
    acts = _check_actions(actions, model.modalities_)
    opts = _cost_args(args, acts)
    opts["costs"] = _full_costs(opts["costs"], [a for a, ms in acts.items() if not set(ms) <= set(initial)])
    res = evaluate(model, test, initial, methods, actions=actions, n_samples=_samples(args.samples),
                   seeds=args.seeds, random_state=args.seed, progress=not args.quiet,
                   mc=None if args.adaptive_mc is None else AdaptiveMC(target_se=args.adaptive_mc), **opts)
    if args.json_out:
        from .util import atomic_write_text

        atomic_write_text(args.json_out, json.dumps(res, indent=2) + "\n")
    print(format_evaluation(res))
    return 0


def format_evaluation(res: dict) -> str:
    """A plain-text table of an :func:`evaluate` result."""
    lines = [f"initial {','.join(res['initial'])}; {len(res['objects'])} objects; K = {res['n_samples']}; seeds {res['seeds']}"]
    n_steps = len(res["candidates"]) + 1
    head = "method    " + "".join(f"  KL@{s:<3d}" for s in range(n_steps)) + "   acc@0  acc@1  acc@end  IG evals (sd)"
    lines.append(head)
    for m in res["methods"]:
        r = res[m]
        kl = "".join(f"  {v:6.3f}" for v in r["kl"])
        acc = r["accuracy"]
        ev = r["ig_evaluations"]
        lines.append(f"{m:<10s}{kl}   {acc[0]:5.2f}  {acc[1]:5.2f}  {acc[-1]:5.2f}    {ev['mean']:.1f} ({ev['sd']:.1f})")
    for m in res["methods"]:
        if "time" in res[m]:
            lines.append(f"{m}: mean seconds spent per step " + ", ".join(f"{t:.0f}" for t in res[m]["time"]))
    st = res.get("greedy", {}).get("stopping")
    if st:
        end = st["run_to_end"]
        lines.append(f"stopping rules replayed on greedy's runs (run to the end: KL {end['kl']:.3f}, accuracy {end['accuracy']:.2f}):")
        for rule, d in (("best IG <", st["gain_below"]), ("top p >", st["confidence_above"])):
            for thr, r in d.items():
                extra = f", {r['seconds_saved']:.0f} s saved" if "seconds_saved" in r else ""
                lines.append(f"  {rule} {thr:>5s}: {r['actions_saved']:.2f} actions saved{extra}, KL {r['kl']:.3f}, accuracy {r['accuracy']:.2f}")
    return "\n".join(lines)
