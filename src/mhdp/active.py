"""Active perception on a fitted MHDP: the information gain of actions, per object.

This module joins the model (:mod:`mhdp.model`: recognition gives posterior
samples) to the estimator (:mod:`mhdp.infogain`: the Monte Carlo information
gain of a set of modalities). An *action* is a name mapped to the modalities
it yields (one modality each in the paper).

* :class:`RecognitionSettings` -- how an object is recognised (K, chains,
  burn-in, resamples, calibration, target): one set for every caller;
* :class:`ModelPerception` -- one model's recognition and IG of any set of
  actions from a recognition's posterior samples, shared by all candidates
  of a decision;
* :class:`ActivePerception` -- the perceiver over C >= 1 models (one model,
  or an ensemble): its members, their caches and the one decision path;
  :func:`as_perceiver` is how sessions, plans, the protocol, the server and
  the environment get one;
* :class:`RecognitionCache` -- one object's observations, validated and
  resampled once on arrival, and its recognitions per set of modalities,
  seeded per set (the same set gives the same posterior whoever asks);
* :class:`mhdp.decision.AdaptiveMC` -- how many posterior samples an IG evaluation, and a
  decision, uses; :meth:`ActivePerception.decide` draws more recognitions
  only while the best two actions are not separated (:data:`mhdp.decision.DECISION_MC`,
  the default of sessions, the protocol and :func:`mhdp.session.plan`), then breaks a
  remaining statistical tie by a documented rule.

Why: on the authors' Experiment 1 data the first action after vision changed
with the session's seed for 2-3 of 17 objects. Those were near-ties: the best
two gains within 1-2 standard errors of their *paired* difference (the chain
noise they share cancels in it; what is left is about 0.01 nats at K = 5,000,
much of it from the virtual observations). 10-50 chains at the same K or a
longer burn-in shrank it by 0-30%, not enough; four times the samples halve
it, so more samples are spent, but only where the choice is not yet clear
(``bench/bench_stability.py``).

The objectives built on it are in :mod:`mhdp.objectives`, the optimizers in
:mod:`mhdp.selection`, the robot's ask/tell loop in :mod:`mhdp.session` and
the simulated protocol of the paper in :mod:`mhdp.protocol`.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from typing import Mapping, Sequence

import numpy as np

from ._validation import check_int, check_random_state, is_int, normalize_actions, remaining_actions, spawn_seed
from ._balance import round_to_total
from .data import resample_counts
from .errors import InputError
from .decision import AdaptiveMC, Decided, combine, contenders, decision_loop, draw_value, ensemble_difference, mean_estimate
from .ensemble import as_caches, as_models, ensemble_seeds
from .infogain import IGEstimate, _information_gain_terms, _label_information_gain_terms
from .labels import TARGETS, label_table
from .model import MAX_BURN_IN, Recognition

__all__ = [
    "ActivePerception",
    "RecognitionCache",
    "kl_divergence",
    "resample_agreement",
    "set_code",
]

_KL_FLOOR = 1e-10
# numba's parallel kernels are entered one call at a time: its "workqueue" threading layer (the fallback when
# neither TBB nor OpenMP is there) aborts when two Python threads run parallel kernels at once. Sessions in
# separate threads thus interleave between kernel calls, each call still using every core.
_KERNEL_LOCK = threading.RLock()


def effective_features(model) -> dict:
    """Per modality, how many features of a new object the model's categories can vouch for (N_eff^m <= N^m).

    One categorical per category assumes that an object's features are
    independent draws from its category's emission; real histograms vary more
    between the objects of one category (overdispersion), so a real histogram
    tells less than its N features, and the information gain expected under the
    model overstates what a view delivers (on a labelled multi-view set the
    realised KL after a view was 1.5-1.8 times the gain predicted for it). By
    the method of moments on the training objects (each against its argmax
    category): phi^m = sum_j ||p_j - theta_k||^2 / sum_j (1 - ||theta_k||^2) / N_j,
    the ratio of the observed spread of the objects' proportions around their
    category to the multinomial spread; for a Dirichlet-multinomial it is
    (N + c) / (1 + c), and N_eff = N^m / phi^m (at least 1, at most N^m).
    A modality of several variables (``model.variables_``) keeps its N^m:
    each variable yields one feature, which cannot be scaled down. theta_k are
    the categories' predictive means before any likelihood temperature
    (:meth:`mhdp.model.MHDP.temper`): tempering corrects the likelihood, not the spread
    of the histograms. Computed once per fitted state (kept on the model; a refit replaces the arrays it is keyed on).
    """
    cached = getattr(model, "_effective_features", None)
    if cached is not None and cached[0] is model.category_counts_:
        return dict(cached[1])
    C = model.n_categories_
    variables = getattr(model, "variables_", None) or {}
    out = {}
    for m in model.modalities_:
        n_m = model.n_features(m)
        if variables.get(m):  # one feature per variable: nothing to scale down (a variable yields one or none)
            out[m] = max(int(n_m), 1)
            continue
        c = np.asarray(model.training_counts_[m], dtype=np.float64)
        tot = c.sum(axis=1)
        keep = tot > 0
        if keep.sum() < 2 or n_m < 1:
            out[m] = max(int(n_m), 1)
            continue
        theta = getattr(model, "_emission_means", model.emissions_)[m][:C][model.training_argmax_[keep]]
        p = c[keep] / tot[keep, None]
        observed = np.sum((p - theta) ** 2)
        expected = np.sum((1.0 - np.sum(theta**2, axis=1)) / tot[keep])
        phi = max(observed / expected, 1.0) if expected > 0 else 1.0
        out[m] = int(min(n_m, max(1, round(n_m / phi))))
    model._effective_features = (model.category_counts_, dict(out))
    return out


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



@dataclasses.dataclass(frozen=True)
class RecognitionSettings:
    """How an object is recognised and its information gains estimated: one set of settings for every perceiver.

    Held by :class:`ActivePerception` (``perceiver.settings``); :class:`mhdp.session.Session`,
    :func:`mhdp.session.plan`, :func:`mhdp.protocol.evaluate`, the server and the Gymnasium environment take
    a perceiver or build one from these (:func:`as_perceiver`), so the same object with the same seed gets the
    same posterior whichever of them recognises it.

    Parameters
    ----------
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
    n_resamples : int, default=1
        R: where the model resamples histograms to N^m, a
        :class:`RecognitionCache` keeps R independent resamples of every
        observation and pools their recognitions (K / R samples each, so a
        recognition still has K samples and an IG evaluation costs the same):
        a decision does not hang on one random resample, and the IG's
        standard error (batch means over the chains of all resamples)
        includes the spread between resamples. K must be a multiple of R.
    calibrate : bool, default=True
        Use :func:`effective_features`: a new object's histogram of modality m
        is scaled down (deterministically) to N_eff^m features before
        recognition, and the virtual observations of the IG have N_eff^m
        features, so that the expected gain matches what a view really
        delivers when the objects of a category vary more than the model's
        categoricals allow; on data the model fits (multinomial histograms)
        N_eff^m is close to N^m and little changes. False is the paper's
        estimator (the reproductions use it).
    target : {"category", "labels"}, default="category"
        What the information gain is about. ``"category"`` is the paper's
        ``I(z; X^A)``. ``"labels"`` needs the training labels
        (``model.training_labels_``) and uses ``I(L; X^A)`` with
        ``P(L | category)`` from :func:`mhdp.labels.label_table`
        (:func:`mhdp.infogain.label_information_gain`): when the categories
        are finer than the labels, an action that only tells two categories
        of one label apart gains nothing.

    See Also
    --------
    RecognitionSettings.paper : the paper's estimator (``calibrate=False``), used by the reproductions.
    """

    #: Largest K accepted (the samples are a K x (C+1) float array).
    MAX_SAMPLES = 1_000_000

    n_samples: int = 5000
    n_chains: int = 4
    burn_in: int = 100
    n_resamples: int = 1
    calibrate: bool = True
    target: str = "category"

    def __post_init__(self):
        n_samples = check_int("n_samples", self.n_samples, minimum=2, maximum=self.MAX_SAMPLES)
        check_int("burn_in", self.burn_in, minimum=0, maximum=MAX_BURN_IN)
        check_int("n_chains", self.n_chains, minimum=1)
        n_resamples = check_int("n_resamples", self.n_resamples, minimum=1, maximum=64)
        if n_samples % n_resamples:
            raise InputError(f"n_samples ({n_samples}) must be a multiple of n_resamples ({n_resamples})")
        if self.target not in TARGETS:
            raise InputError(f"target must be one of {', '.join(TARGETS)}, got {self.target!r}")

    @classmethod
    def paper(cls, **changes) -> "RecognitionSettings":
        """The paper's estimator: no calibration (the reproductions of :mod:`mhdp.experiments`); ``changes`` as the fields."""
        return cls(**{"calibrate": False, **changes})

    def to_dict(self) -> dict:
        """The settings as plain data (JSON-ready)."""
        return dataclasses.asdict(self)


class ModelPerception:
    """One fitted model's recognition and information-gain estimator (one member of an :class:`ActivePerception`).

    Parameters
    ----------
    model : MHDP
        A fitted model.
    actions : dict, optional
        Action name -> modalities it yields. Default: the model's
        ``actions_`` (from the data's ``modalities.toml``), else one action
        per modality.
    settings : RecognitionSettings, optional
        Default: ``RecognitionSettings()``.
    random_state : None, int or numpy.random.Generator
        The stream used when a method is called without one.

    Attributes
    ----------
    n_chains : int
        The chains the K samples are split over: the largest divisor of
        ``K / n_resamples`` up to ``settings.n_chains``.
    features : dict
        N_eff^m (``settings.calibrate``, :func:`effective_features`), else N^m.
    label_table : LabelTable or None
        P(label | category) when ``settings.target == "labels"``.
    """

    def __init__(self, model, actions=None, settings: RecognitionSettings | None = None, random_state=None):
        model._check_fitted()
        settings = RecognitionSettings() if settings is None else settings
        if not isinstance(settings, RecognitionSettings):
            raise InputError(f"settings must be a RecognitionSettings, got {type(settings).__name__}")
        self.settings = settings
        self.target = settings.target
        #: P(label | category) when ``target="labels"``, else None
        self.label_table = label_table(model) if settings.target == "labels" else None
        self.model = model
        if actions is None:
            actions = getattr(model, "actions_", None)
        self.actions = normalize_actions(actions, model.modalities_)
        self.n_samples = int(settings.n_samples)
        self.burn_in = int(settings.burn_in)
        self.n_resamples = int(settings.n_resamples)
        # the samples are split evenly: the largest chain count <= n_chains that divides K (per resample)
        self.n_chains = math.gcd(self.n_samples // self.n_resamples, int(settings.n_chains))
        self.rng = check_random_state(random_state)
        self.calibrate = bool(settings.calibrate)
        self.features = effective_features(model) if self.calibrate else {m: model.n_features(m) for m in model.modalities_}

    def temper(self, counts: Mapping) -> dict:
        """With ``calibrate``: each histogram scaled down to N_eff^m features (a no-op otherwise)."""
        if not self.calibrate:
            return dict(counts)
        return {m: round_to_total(c, self.features[m], up=False) for m, c in counts.items()}

    def _rng(self, random_state) -> np.random.Generator:
        """``random_state`` as a generator, or this object's own stream when it is None."""
        return self.rng if random_state is None else check_random_state(random_state)

    def cache(self, seed: int) -> "RecognitionCache":
        """A new :class:`RecognitionCache` for one object, seeded by ``seed``."""
        return RecognitionCache(self, seed)

    def prepare(self, observation: Mapping, random_state=None) -> dict:
        """Validate an observation and resample it once to the model's N^m (see :meth:`MHDP.prepare_observation`)."""
        rng = self._rng(random_state)
        return self.temper(self.model.prepare_observation(observation, rng))

    def recognize(self, observation: Mapping, modalities=None, random_state=None, prepared: bool = False):
        """Posterior samples of an object from the given modalities of ``observation``.

        With ``prepared=True`` the observation was already resampled by
        :meth:`prepare` and is used as it is.
        """
        obs = observation if modalities is None else {m: observation[m] for m in modalities}
        rng = self._rng(random_state)
        with _KERNEL_LOCK:
            return self.model.recognize(obs, self.n_samples, burn_in=self.burn_in, n_chains=self.n_chains, random_state=rng,
                                        resample=not prepared)

    def recognize_many(self, observations: Sequence[Mapping], random_state=None, prepared: bool = False,
                       n_samples: int | None = None):
        """:meth:`recognize` for several observations at once (chains in parallel), ``n_samples`` (default K) each."""
        rng = self._rng(random_state)
        with _KERNEL_LOCK:
            return self.model.recognize_batch(list(observations), self.n_samples if n_samples is None else n_samples,
                                              burn_in=self.burn_in, n_chains=self.n_chains, random_state=rng,
                                              resample=not prepared)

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
        return self._gain_terms(recognition, actions, random_state, n_samples, modalities)[0]

    def _gain_terms(self, recognition, actions, random_state=None, n_samples=None, modalities=None):
        """:meth:`set_gain` and ``(influence terms in chain order or None, number of batches)``."""
        mods = self.modalities_of(actions)
        if modalities:
            extra = set(modalities)
            for m in extra:
                if m not in self.model.emissions_:
                    raise InputError(f"unknown modality {m!r}; the model has {list(self.model.modalities_)}")
            mods = tuple(m for m in self.model.modalities_ if m in extra or m in mods)
        n_batches = 5 * recognition.n_chains
        if not mods:
            return IGEstimate(0.0, 0.0, 0, 0), (None, n_batches)
        rng = self._rng(random_state)
        # a modality of several variables contributes one independent part per variable (MHDP.emission_blocks)
        parts = [p for m in mods for p in self.model.emission_blocks(m, self.features[m])]
        em = [e for e, _ in parts]
        counts = [n for _, n in parts]
        # batch means over five batches per chain: long enough for the chains' autocorrelation
        with _KERNEL_LOCK:
            pi = _chain_prefix(recognition, n_samples)
            if self.label_table is None:
                est, phi = _information_gain_terms(pi, em, counts, n_samples=None, random_state=rng, n_batches=n_batches,
                                                   check_rows=False)  # a fitted model's emissions
            else:
                est, phi = _label_information_gain_terms(pi, self.label_table.prob, em, counts, n_samples=None,
                                                         random_state=rng, n_batches=n_batches, check_rows=False)
        return est, (phi, n_batches)

    def adaptive_gain(self, recognition, actions: Sequence[str], mc: AdaptiveMC, threshold: float | None = None,
                      random_state=None) -> IGEstimate:
        """IG of a set of actions with as few posterior samples as the target error allows (see :class:`AdaptiveMC`)."""
        rng = self._rng(random_state)
        if mc.k_min is None:
            return self.set_gain(recognition, actions, random_state=rng)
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
        the actions that yield a modality not yet observed. Each call
        resamples the observation afresh; a controller deciding step after
        step should use :class:`mhdp.session.Session`, which resamples each
        observation once and keeps the posterior.
        """
        rng = self._rng(random_state)
        rec = self.recognize(self.prepare(observation, rng), random_state=rng, prepared=True)
        if candidates is None:
            candidates = remaining_actions(self.actions, observation)
        return {a: self.set_gain(rec, [a], random_state=rng) for a in candidates}




class ActivePerception:
    """Active perception on C >= 1 fitted models: recognitions, information gains and decisions among actions.

    One fitted :class:`~mhdp.model.MHDP`, or an ensemble: several models fitted
    on the same data with different seeds (:func:`mhdp.ensemble.fit_ensemble`;
    the same modalities, bins and actions, checked by
    :func:`mhdp.ensemble.check_ensemble`). Every decision is by the gain
    averaged over the models, IG_bar(a) = mean_c IG_c(a), with standard error
    sqrt(sum_c se_c^2) / C (:mod:`mhdp.ensemble`); with one model that is the
    model's own gain bit for bit. Each model recognises with its own
    :class:`ModelPerception` (:attr:`members`) and its own recognition cache
    (:meth:`caches`).

    Parameters
    ----------
    model : MHDP or sequence of MHDP
    actions : dict, optional
        Action name -> modalities it yields (default: the model's actions,
        else one per modality).
    settings : RecognitionSettings, optional
        How every model recognises (default ``RecognitionSettings()``).
    random_state : None, int or numpy.random.Generator
        Each member's stream for calls without one (the same value passed to
        every member).
    """

    def __init__(self, model, actions=None, settings: RecognitionSettings | None = None, random_state=None):
        models = as_models(model)
        self.members = tuple(ModelPerception(m, actions, settings, random_state=random_state) for m in models)
        self.settings = self.members[0].settings

    @property
    def models(self) -> tuple:
        """The fitted models (one unless it is an ensemble)."""
        return tuple(m.model for m in self.members)

    @property
    def model(self):
        """The first model (categories are not aligned across models: posteriors are reported per model)."""
        return self.members[0].model

    @property
    def n_models(self) -> int:
        return len(self.members)

    @property
    def actions(self) -> dict:
        """Action name -> the modalities it yields (the same for every model)."""
        return self.members[0].actions

    @property
    def n_samples(self) -> int:
        """K of every recognition of every model."""
        return self.members[0].n_samples

    def recognize(self, observation: Mapping, random_state=0):
        """The first model's recognition of an object from everything in ``observation``.

        Seeded as :class:`mhdp.session.Session` and :func:`mhdp.session.plan`
        of the same ``random_state`` recognise it (``caches(object_seed(random_state))``):
        the same object with the same seed has the same posterior whichever of them is asked.
        """
        cache = self.caches(object_seed(random_state))[0]
        cache.add(observation)
        return cache(cache.observed)  # nothing observed: the prior (MHDP.recognize)

    def caches(self, seed: int) -> list:
        """One new :class:`RecognitionCache` per model for one object, seeded ``ensemble_seeds(C, seed)`` (the first ``seed``)."""
        return [m.cache(s) for m, s in zip(self.members, ensemble_seeds(self.n_models, seed))]

    def check_caches(self, cache) -> list:
        """``cache`` (one :class:`RecognitionCache` or a sequence) as one cache per model, each of its model, checked."""
        return as_caches(cache, self.models)

    def streams(self, random_state) -> list:
        """One generator per model from ``random_state``: a sequence gives one each; one value gives the first
        model that stream and the others streams seeded from it."""
        if isinstance(random_state, (list, tuple)):
            if len(random_state) != self.n_models:
                raise InputError(f"one random_state per model is needed: {self.n_models} models, {len(random_state)} given")
            return [check_random_state(r) for r in random_state]
        rng = check_random_state(random_state)
        return [rng] + [np.random.default_rng(spawn_seed(rng)) for _ in self.members[1:]]

    def gains(self, observation: Mapping, candidates: Sequence[str] | None = None, random_state=None) -> dict:
        """IG of each candidate action given the observed modalities of ``observation`` (the mean over the models).

        See :meth:`ModelPerception.gains`; model ``c`` draws from
        ``streams(random_state)[c]`` (a None ``random_state`` uses each member's own stream).
        """
        rngs = [None] * self.n_models if random_state is None else self.streams(random_state)
        per = [m.gains(observation, candidates, random_state=r) for m, r in zip(self.members, rngs)]
        return {a: combine([p[a] for p in per]) for a in per[0]}

    def decide(self, caches, actions: Sequence[str], mc: AdaptiveMC, *, modalities=None, costs=None,
               first: Sequence | None = None, memos: Sequence | None = None) -> Decided:
        """The best of ``actions`` given the observed ``modalities``, with more recognitions for near-ties.

        See :class:`mhdp.decision.AdaptiveMC` (``max_draws``, ``z``,
        ``break_ties``). Draw ``r`` of model ``c`` is
        ``caches[c].redraw(modalities, r)`` (draw 0 is the cache's own
        recognition); the virtual observations of action ``a`` in draw ``r``
        are seeded ``[seed_c, 1 + set_code(modalities), r, 1 +
        set_code(modalities of a)]``, so the result depends neither on the
        order of the calls nor on the other candidates. The gain of an action
        in a draw is the mean over the models, its standard error, and that of
        a difference of two actions (paired within each model), ``sqrt(sum_c
        se_c^2) / C``; a draw adds one recognition per model. With ``costs``
        the gains per unit cost are compared.

        Parameters
        ----------
        caches : RecognitionCache or sequence of RecognitionCache
            The object's recognitions, one cache per model.
        actions : sequence of str
            The candidates, in tie-breaking order.
        mc : AdaptiveMC
        modalities : iterable of str, optional
            The observed set to condition on (default: all the first cache holds).
        costs : dict, optional
            Action -> cost > 0.
        first : sequence of mapping, optional
            Per model, action -> ``(IGEstimate, terms)`` already computed on
            draw 0 (as kept by :class:`mhdp.objectives.AdaptiveObjective`); the
            others are computed here.
        memos : sequence of dict, optional
            Per model, the evaluations of the draws kept between calls (a
            caller deciding again among a growing set of actions passes the same dicts).

        Returns
        -------
        Decided
            ``estimates`` are the averaged gains (mean over the draws of the
            per-draw means over the models; ``n_samples`` counts every sample
            of every model), ``draws`` the recognitions per model.
        """
        caches = self.check_caches(caches)
        actions = list(actions)
        if not actions:
            raise InputError("decide needs at least one candidate action")
        C = self.n_models
        first = [{} for _ in range(C)] if first is None else [dict(f or {}) for f in first]
        memos = [{} for _ in range(C)] if memos is None else list(memos)
        if len(first) != C or len(memos) != C:
            raise InputError(f"decide needs first and memos per model ({C})")
        mods = frozenset(caches[0].observed if modalities is None else modalities)
        modalities_ = self.model.modalities_
        code = 1 + set_code(modalities_, mods)
        mcode = {a: 1 + set_code(modalities_, self.actions[a]) for a in actions}
        w = {a: 1.0 / float(costs[a]) if costs is not None else 1.0 for a in actions}
        draws = {a: [] for a in actions}  # action -> per draw, a tuple over the models of (IGEstimate, phi, n_batches)

        def one(c, a, r):
            member, cache, memo = self.members[c], caches[c], memos[c]
            if r == 0:
                got = first[c].get(a)
                if got is not None and got[1][0] is not None and got[0].n_samples == cache(mods).samples.shape[0]:
                    return got[0], got[1][0], got[1][1]
                if got is not None and got[1][0] is None and got[0].stderr == 0:
                    return got[0], None, got[1][1]  # an exact value
            key = (cache.seed, mods, tuple(self.actions[a]), r)
            if key not in memo:
                rec = cache(mods) if r == 0 else cache.redraw(mods, r)
                est, (phi, nb) = member._gain_terms(rec, [a], random_state=np.random.default_rng([cache.seed, code, r, mcode[a]]))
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

    def __repr__(self) -> str:
        return f"ActivePerception(n_models={self.n_models}, actions={list(self.actions)}, settings={self.settings})"


def object_seed(random_state) -> int:
    """The seed of an object's recognition caches: an int >= 0 is the seed itself, a Generator or None draws one."""
    if is_int(random_state) and int(random_state) >= 0:
        return int(random_state)
    return spawn_seed(check_random_state(random_state))


def as_perceiver(perceiver, actions=None, settings: RecognitionSettings | None = None) -> ActivePerception:
    """The one way a session, a plan, the protocol, the server and the environment get their :class:`ActivePerception`.

    ``perceiver`` is an :class:`ActivePerception` (used as it is; ``settings``
    must then be None or its own, and other ``actions`` give a perceiver of
    the same models and settings on those actions), a fitted model, or a
    sequence of models (an ensemble), from which one is built with
    ``actions`` and ``settings``.
    """
    if isinstance(perceiver, ActivePerception):
        if settings is not None and settings != perceiver.settings:
            raise InputError("give the recognition settings to the ActivePerception, not again beside it "
                             f"({settings} differs from its {perceiver.settings})")
        if actions is None or normalize_actions(actions, perceiver.model.modalities_) == perceiver.actions:
            return perceiver
        return ActivePerception(perceiver.models, actions, perceiver.settings)
    return ActivePerception(perceiver, actions, settings)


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


def set_code(modalities: Sequence[str], key) -> int:
    """A set of modalities as an integer (bit i = modality i of ``modalities``): the seed of its recognition."""
    return int(sum(1 << i for i, m in enumerate(modalities) if m in key))


class RecognitionCache:
    """One object's observations and its recognitions per set of modalities.

    Every observation is validated and resampled to the model's N^m once, when
    it arrives (:meth:`add`): modality ``m`` (index ``i`` in the model) with the
    generator seeded ``[seed, 0, i, r]`` for resample ``r``, so the result does
    not depend on the order in which the modalities arrive. The recognition of
    a set ``S`` (:meth:`__call__`) is seeded ``[seed, 1 + set_code(S)]`` and
    kept: the same set gives the same posterior whichever method, session or
    analysis reaches it (paired comparisons). With ``ap.n_resamples = R > 1``
    the R resamples are recognised side by side and their samples pooled.

    Parameters
    ----------
    ap : ModelPerception
        The model's member of the perceiver (``ActivePerception.caches`` makes one cache per member).
    seed : int
    """

    def __init__(self, ap: ModelPerception, seed: int):
        self.ap = ap
        self.seed = int(seed)
        self.observed: dict = {}  # modality -> counts (the first resample)
        self._resampled: list = [dict() for _ in range(ap.n_resamples)]
        self.recs: dict = {}
        self.split: dict = {}  # set -> the recognitions of the R resamples
        self._redraws: dict = {}  # (set, draw) -> further independent recognitions (near-tie decisions)
        self._raw: dict = {}  # modality -> the validated counts before resampling (modalities the model resamples)

    def add(self, observation: Mapping) -> dict:
        """Validate and resample newly observed modalities; all-zero histograms (not observed) are skipped.

        Returns the added modalities' counts (first resample). Raises
        :class:`~mhdp.errors.InputError` for a modality observed twice.
        """
        model = self.ap.model
        obs = {m: c for m, c in dict(observation).items() if np.asarray(c).sum() > 0} if observation else {}
        if not obs:
            return {}
        obs = model.prepare_observation(obs, resample=False)
        twice = [m for m in obs if m in self.observed]
        if twice:
            raise InputError(f"modality {twice[0]!r} is observed already")
        for m in model.modalities_:
            if m not in obs:
                continue
            i = model.modalities_.index(m)
            n = model.resample_.get(m)
            for r, store in enumerate(self._resampled):
                c = obs[m]
                if n is not None:
                    c = resample_counts(c, n, np.random.default_rng([self.seed, 0, i, r]))
                store[m] = self.ap.temper({m: c})[m]
            self.observed[m] = self._resampled[0][m]
            if n is not None:
                self._raw[m] = obs[m]
        return {m: self.observed[m] for m in obs}

    @property
    def resamples(self) -> list:
        """The R resampled versions of the observations (modality -> counts each); the first is :attr:`observed`."""
        return [dict(s) for s in self._resampled]

    def rechain(self, seed: int) -> "RecognitionCache":
        """A cache holding the same (already resampled) observations whose recognitions use new chains (``seed``)."""
        new = RecognitionCache(self.ap, seed)
        new.observed = dict(self.observed)
        new._resampled = [dict(s) for s in self._resampled]
        new._raw = dict(self._raw)
        return new

    def __call__(self, mods) -> Recognition:
        """The recognition from the modalities ``mods`` (a subset of those observed)."""
        key = frozenset(mods)
        if key not in self.recs:
            missing = sorted(key - set(self.observed))
            if missing:
                raise InputError(f"modality {missing[0]!r} has not been observed")
            rng = np.random.default_rng([self.seed, 1 + set_code(self.ap.model.modalities_, key)])
            self.recs[key], self.split[key] = self._recognize(key, rng)
        return self.recs[key]

    def _recognize(self, key, rng, stores=None):
        """(the recognition of ``key`` pooled over the R resamples, the R recognitions)."""
        modalities = self.ap.model.modalities_
        subs = [{m: store[m] for m in modalities if m in key} for store in (stores or self._resampled)]
        if len(subs) == 1:
            rec = self.ap.recognize(subs[0], random_state=rng, prepared=True)
            return rec, [rec]
        recs = self.ap.recognize_many(subs, random_state=rng, prepared=True, n_samples=self.ap.n_samples // len(subs))
        smp = np.concatenate([r.samples for r in recs])
        return Recognition(posterior=smp.mean(axis=0), samples=smp, modalities=recs[0].modalities,
                           n_chains=sum(r.n_chains for r in recs)), recs

    def redraw(self, mods, draw: int) -> Recognition:
        """Another independent recognition of the set ``mods`` (kept): fresh chains, seeded ``[seed, 1 + set code, draw]``.

        ``draw = 0`` is the cache's own recognition (:meth:`__call__`); the
        others, the extra draws of a near-tie decision
        (:meth:`ActivePerception.decide`), use new chains and, for the
        modalities the model resamples to N^m (``resample``), fresh resamples
        of the observation (seeded ``[seed, 0, i, draw * R + r]``), so that a
        decision does not hang on one random resample either.
        """
        draw = check_int("draw", draw, minimum=0)
        if draw == 0:
            return self(mods)
        key = (frozenset(mods), draw)
        if key not in self._redraws:
            self(mods)  # validates the set
            model = self.ap.model
            rng = np.random.default_rng([self.seed, 1 + set_code(model.modalities_, key[0]), draw])
            stores = None
            if any(m in self._raw for m in key[0]):  # fresh resamples too: the draw repeats every random step
                R = len(self._resampled)
                stores = []
                for r, store in enumerate(self._resampled):
                    fresh = dict(store)
                    for m in key[0]:
                        if m in self._raw:
                            i = model.modalities_.index(m)
                            c = resample_counts(self._raw[m], model.resample_[m],
                                                np.random.default_rng([self.seed, 0, i, draw * R + r]))
                            fresh[m] = self.ap.temper({m: c})[m]
                    stores.append(fresh)
            self._redraws[key] = self._recognize(key[0], rng, stores)[0]
        return self._redraws[key]

    def per_resample(self, mods) -> list:
        """The recognitions of each resample (K / R samples each) pooled in ``self(mods)``."""
        self(mods)
        return self.split[frozenset(mods)]


def resample_agreement(ap: ModelPerception, cache: RecognitionCache, action: str, candidates: Sequence[str],
                       random_state=None) -> float:
    """Share of the cache's R resamples on which ``action`` has the highest IG among ``candidates`` (1.0 when R = 1)."""
    rng = check_random_state(random_state)
    parts = cache.per_resample(cache.observed)
    if len(parts) == 1:
        return 1.0
    wins = 0
    for rec in parts:
        vals = {a: ap.set_gain(rec, [a], random_state=rng).value for a in candidates}
        wins += max(vals, key=vals.get) == action
    return wins / len(parts)

