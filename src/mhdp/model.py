"""The Multimodal Hierarchical Dirichlet Process (MHDP) estimator.

A Chinese restaurant franchise whose restaurants are objects and whose
customers are the features of several modalities (Nakamura et al. 2011;
section 3 of Taniguchi, Takano & Yoshino). Each modality m has its own
Dirichlet(alpha0^m)-categorical emission per category and a weight w^m with
which its features count at a table. Learning is collapsed Gibbs sampling of
the table of every feature and the dish (category) of every table; the number
of categories is inferred.

Weights and the joint distribution
----------------------------------
A feature of modality m joins a table in proportion to the table's weighted
size (the sum of the weights of its features) times its predictive, and opens
a new one in proportion to lambda; the emission counts are weighted too.

* With one weight w for every modality these are the Gibbs conditionals of a
  proper joint distribution: the seating is a Chinese restaurant process of
  customers of weight w (exchangeable; the same law as an unweighted CRP
  with concentration lambda / w), and the emissions are Dirichlet-multinomial
  with pseudo-count alpha0 / w. The sampler then samples that posterior
  exactly (``tests/test_model.py`` checks it by enumeration at w = 2.5), and
  :attr:`MHDP.log_joint_` is its log joint.
* With different weights per modality the seating conditionals are not those
  of any joint distribution. Take one object, a table S of other features
  and two features i, j of weights w_i, w_j, and let every modality have one
  bin (so every predictive is 1 and only the seating matters). If a law g
  over seatings had these conditionals, moving i and then j, or j and then
  i, from {S}, {i}, {j} (shorthand: the rest of the seating fixed) to
  {S + i + j} would give

      g(S+i+j) / g(S, i, j) = [(W_S + w_j) / lambda] [W_S / lambda]   (i joins j, then S)
                            = [(W_S + w_i) / lambda] [W_S / lambda]   (j joins i, then S)

  (W_S the weighted size of S; each factor the ratio of the conditional
  weights of joining a table and of opening one), which needs w_i = w_j.
  The sampler is then a heuristic reweighting, as in the paper; the log joint
  reported is the one of the unit-weight model evaluated in weighted counts.
  ``tests/test_model.py`` checks the single token move against its formula
  for modality-specific weights.

The compiled sampler lives in :mod:`mhdp._gibbs` (state, driver and kernels)
and recognition in :mod:`mhdp._recognize`; this module holds the estimator,
its validation, recognition results and model files.
"""

from __future__ import annotations

import copy
import dataclasses
import io as _stdio
import json
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from sklearn.base import BaseEstimator, ClusterMixin
from sklearn.exceptions import NotFittedError

from . import _modelfile, _recognize, _resources
from ._balance import round_to_total, variable_blocks
from ._gibbs import TrainState
from ._validation import MAX_PARAMETER, check_int, check_known_modalities, check_positive, check_random_state, is_int, is_real, per_modality, spawn_seed
from ._version import __version__
from .data import Dataset, load_dataset, validate_observation
from .errors import InputError
from .labels import fit_temperature, temper_emissions
from .representation import FittedRepresentation, Representation, resolve_representation
from .util import atomic_write_bytes

__all__ = ["MHDP", "Recognition", "NotFittedModelError", "MAX_PARAMETER"]

_U32 = 2**32 - 1


class NotFittedModelError(InputError, NotFittedError):
    """A model used before :meth:`MHDP.fit` or :meth:`MHDP.load` (an :class:`InputError` and scikit-learn's
    ``NotFittedError``)."""


@dataclasses.dataclass(frozen=True)
class Recognition:
    """Result of recognising a new object.

    Attributes
    ----------
    posterior : ndarray of shape (C+1,)
        Mean of the posterior samples of P(k | X_j) (equation 3); the last
        entry is the mass of a not-yet-seen category.
    samples : ndarray of shape (S, C+1)
        The posterior samples themselves, one per kept sweep, chain after
        chain, in chain order.
    modalities : tuple of str
        The modalities the recognition used.
    n_chains : int
        Number of independent chains the samples come from.
    """

    posterior: np.ndarray
    samples: np.ndarray
    modalities: tuple
    n_chains: int = 1

    @property
    def argmax(self) -> int:
        """The most probable category (``C`` means the not-yet-seen one)."""
        return int(np.argmax(self.posterior))


def _state_inputs(mats, mods, weights, alpha0, variables):
    """The sampler's count matrices, weights and alpha0: a modality of V variables becomes V blocks of bins,
    each normalised on its own (consecutive blocks, so the global bins and the category counts keep their order)."""
    weights = np.asarray(weights, dtype=np.float64)
    alpha0 = np.asarray(alpha0, dtype=np.float64)
    if not any(variables.get(m) for m in mods):
        return list(mats), weights, alpha0
    out, w, a = [], [], []
    for c, m, wm, am in zip(mats, mods, weights, alpha0):
        blocks = variable_blocks(c, variables.get(m))
        out.extend(blocks)
        w.extend([wm] * len(blocks))
        a.extend([am] * len(blocks))
    return out, np.array(w), np.array(a)


#: Bytes per feature and chain of a recognition (the token array and the chain's per-table arrays).
_REC_BYTES_PER_TOKEN = 96
#: Largest burn-in of a recognition (sweeps per chain).
MAX_BURN_IN = 10**6
#: Largest thinning of a recognition.
MAX_THIN = 10**4
#: Bytes per feature of the training state (token, table and slot arrays, and the token build).
_FIT_BYTES_PER_TOKEN = 40


@dataclasses.dataclass
class _PilotRun:
    """A pilot fit's state, its random stream after it, its sweeps, final concentrations and traces."""

    state: TrainState
    rng: np.random.Generator
    n_iter: int
    lam: float
    gamma: float
    traces: tuple

    def argmax(self) -> np.ndarray:
        return np.argmax(self.state.categories()[2], axis=1)


def _check_fit_memory(n_tok: int, n_jobs: int, what: str = "") -> None:
    """Refuse a fit (or a pilot fit, ``what``) of ``n_tok`` features, ``n_jobs`` chains at a time, that would need more
    memory than :func:`mhdp._resources.memory_budget` allows (InputError, before anything is allocated)."""
    need = n_tok * _FIT_BYTES_PER_TOKEN * n_jobs
    if need > _resources.memory_budget():
        raise InputError(
            f"{n_tok} features would need about {_resources.gib(need)} of memory"
            f"{f' ({n_jobs} chains at a time)' if n_jobs > 1 else ''}{f' for {what}' if what else ''}, more than "
            f"{_resources.describe_budget()}: resample the histograms to fewer features (resample=N^m)"
            f"{' or run fewer chains at a time (n_jobs)' if n_jobs > 1 else ''}")


def _check_n_jobs(n_jobs, n_chains) -> int:
    """Chains run at a time: None -> min(n_chains, cores), -1 -> cores, else an int >= 1."""
    cores = os.cpu_count() or 1
    if n_jobs is None:
        return max(1, min(check_int("n_chains", n_chains, minimum=1), cores))
    n_jobs = check_int("n_jobs", n_jobs, minimum=-1)
    if n_jobs == 0:
        raise InputError("n_jobs must be a positive number of threads, -1 (all cores) or None")
    return cores if n_jobs == -1 else n_jobs


def _mean_pairwise_ari(labelings) -> float:
    """Mean adjusted Rand index over the pairs of labelings (NaN with fewer than two)."""
    from sklearn.metrics import adjusted_rand_score

    vals = [adjusted_rand_score(labelings[a], labelings[b])
            for a in range(len(labelings)) for b in range(a + 1, len(labelings))]
    return float(np.mean(vals)) if vals else float("nan")


@dataclasses.dataclass(frozen=True)
class _FitConfig:
    """The validated parameters of one fit."""

    n_iter: int
    lam: float
    gamma: float
    hyper: tuple
    weights: dict
    alpha0: dict
    split_merge: int
    n_chains: int = 1
    n_jobs: int = 1
    progress: bool = False
    variables: dict = dataclasses.field(default_factory=dict)


def _as_dataset(X, y, what: str = "X") -> Dataset:
    """``fit``'s and ``predict``'s input as a Dataset: a Dataset, a mapping modality -> (J, d_m) counts, a 2-D
    array of counts (one modality ``"x"``) or a dataset folder; ``y``, when given, the objects' integer labels."""
    if isinstance(X, Dataset):
        ds = X
    elif isinstance(X, (str, os.PathLike)):
        ds = load_dataset(X)
    elif isinstance(X, Mapping):
        mods = [str(m) for m in X]
        if not mods:
            raise InputError(f"{what} maps no modality to counts")
        counts = {str(m): np.asarray(c) for m, c in X.items()}
        n = {c.shape[0] if c.ndim == 2 else -1 for c in counts.values()}
        if len(n) != 1 or -1 in n:
            raise InputError(f"{what} must map every modality to a 2-D array of counts with one row per object")
        ds = Dataset(mods, counts, [str(j) for j in range(n.pop())], source=what)
    else:
        a = np.asarray(X)
        if a.ndim != 2:
            raise InputError(f"{what} must be a Dataset, a mapping modality -> counts, a 2-D array of counts or a "
                             f"dataset folder, got {type(X).__name__}")
        ds = Dataset(["x"], {"x": a}, [str(j) for j in range(a.shape[0])], source=what)
    if y is not None:
        y = np.asarray(y)
        if y.shape != (len(ds.object_ids),) or y.dtype.kind not in "iub":
            raise InputError(f"y must hold one integer label per object ({len(ds.object_ids)}; -1 = none), "
                             f"got shape {y.shape} of {y.dtype}")
        ds = dataclasses.replace(ds, labels=y.astype(np.int64))
    return ds


class MHDP(ClusterMixin, BaseEstimator):
    """Multimodal Hierarchical Dirichlet Process with a collapsed Gibbs sampler.

    A scikit-learn estimator: the constructor only stores its parameters
    (``clone``, ``get_params`` and ``set_params`` work); :meth:`fit` validates
    them. :meth:`paper` is the paper's model.

    Parameters
    ----------
    n_iter : int, default=200
        Gibbs sweeps over all features and tables.
    lam : float, default=0.1
        Concentration lambda of each object's table process (a new table is
        opened with weight lambda). The defaults (lambda 0.1, gamma 1,
        alpha0 2) were chosen on the real data of Experiment 1 and the
        synthetic recipe of Experiment 2 (``docs/model.md``).
    gamma : float, default=1.0
        Concentration gamma of the dish (category) process.
    alpha0 : float or dict, optional
        Symmetric Dirichlet prior of the emissions: one value for all
        modalities or a dict modality -> value. Modalities it does not set
        take the dataset's ``modalities.toml`` value, else 2.0.
    weights : float or dict, optional
        Modality weight w^m, read the same way (default: ``modalities.toml``,
        else 1). ``docs/model.md`` says what weights mean for the joint.
    representation : {"auto", "dispersion", "paper"} or Representation, default="auto"
        How histograms become the model's features: balancing of modality
        sizes and of overdispersion, one categorical per quantile-binned
        variable, the paper's resampling (:mod:`mhdp.representation`). It is
        fitted with the model and applied to every new object.
    split_merge : int, default=20
        Split-merge proposals on the categories after each sweep (Dahl's
        sequentially allocated split-merge, :mod:`mhdp._splitmerge`): Gibbs
        moves change one table at a time and cannot split a category whose
        objects' features do not repeat within an object, nor merge two big
        ones. 0: Gibbs moves only, as the paper.
    resample_hyper : bool, default=False
        Resample lambda and gamma after each sweep with the auxiliary-variable
        updates of Escobar & West (1995) and Teh et al. (2006), under
        Gamma(``hyper_prior``) priors.
    hyper_prior : tuple of float, default=(1.0, 1.0)
        Shape and rate of the Gamma priors on lambda and gamma.
    random_state : None, int or numpy.random.Generator
        An int seeds the fit. With None or a Generator an int seed is drawn
        from it first; either way the seed used is ``seed_`` and is written to
        the model file.

    lam, gamma, alpha0 and weights must be finite, positive and at most
    :data:`MAX_PARAMETER` (1e6).

    Attributes
    ----------
    seed_ : int
        The seed the fit used: ``MHDP(random_state=seed_)`` refits it bit for bit.
    modalities_ : tuple of str
    dims_ : dict
        Modality -> number of bins.
    weights_, alpha0_ : dict
        The per-modality settings the fit used.
    representation_ : FittedRepresentation
        The representation fitted on the training data (also as
        ``resample_``, ``balance_``, ``balance_rule_``, ``variables_`` and
        ``features_``).
    n_categories_ : int
        Number of categories C in the final state.
    labels_ : ndarray of shape (J,)
        The most probable category of each training object (``training_argmax_``).
    category_counts_ : ndarray of shape (C, sum of dims)
        Weighted feature counts per category and bin.
    category_posterior_ : ndarray of shape (J, C)
        P(k | X_j) of equation (3) for the training objects, final state.
    emissions_ : dict
        Modality -> (C+1, d_m) predictive distribution of a feature under each
        category given the training state; the last row is a new category.
    category_tables_ : ndarray of shape (C,)
        M_k, the number of tables serving each category.
    lam_, gamma_ : float
        The concentrations at the end (differ from the parameters with
        ``resample_hyper``).
    log_joint_ : ndarray of shape (n_iter,)
        Log joint probability of features, tables and dishes after each sweep
        (the exact log joint for one common weight; ``docs/model.md``).
    lam_trace_, gamma_trace_ : ndarray of shape (n_iter,)
    n_tables_ : int
    object_ids_ : list of str
    training_labels_ : ndarray of shape (J,) or None
        The training objects' labels (``labels.csv`` or ``y``; -1 = none).
    training_counts_ : dict
        Modality -> (J, d_m) counts the fit saw (after the representation).
    actions_ : dict or None
        Action name -> modalities, from the dataset's ``modalities.toml``.
    temper_ : dict
        Modality -> the likelihood temperature tau^m of recognition (1.0: none; see :meth:`temper`).
    n_chains_, best_chain_ : int
        Training chains run (``fit(n_chains=...)``) and the one kept.
    chain_log_joint_, chain_score_ : ndarray of shape (n_chains_,)
        Final log joint of each chain, and its mean over the last
        ``max(1, n_iter // 10)`` sweeps (the chain with the highest is kept).
    chain_ari_ : float
        Mean pairwise adjusted Rand index between the chains' training
        argmax (NaN with one chain).
    """

    def __init__(
        self,
        n_iter: int = 200,
        lam: float = 0.1,
        gamma: float = 1.0,
        alpha0=None,
        weights=None,
        representation="auto",
        split_merge: int = 20,
        resample_hyper: bool = False,
        hyper_prior: tuple = (1.0, 1.0),
        random_state=None,
    ):
        self.n_iter = n_iter
        self.lam = lam
        self.gamma = gamma
        self.alpha0 = alpha0
        self.weights = weights
        self.representation = representation
        self.split_merge = split_merge
        self.resample_hyper = resample_hyper
        self.hyper_prior = hyper_prior
        self.random_state = random_state

    @classmethod
    def paper(cls, resample=None, **params) -> "MHDP":
        """The paper's model: Gibbs moves only, one categorical per modality, nothing balanced.

        ``resample`` (modality -> N^m) resamples the histograms as the paper
        does (Experiment 1: :data:`mhdp.data.PAPER_RESAMPLE`); other
        parameters (``n_iter``, ``random_state``, ...) are passed on.
        """
        params.setdefault("split_merge", 0)
        params.setdefault("representation", Representation(balance=None, variables=None, resample=resample))
        return cls(**params)

    # ------------------------------------------------ fitted representation
    @property
    def resample_(self) -> dict:
        """Modality -> N^m the histograms are resampled to at random (None: not resampled)."""
        return self.representation_.resample

    @property
    def balance_(self) -> dict:
        """Modality -> the total its histograms are rounded down to (None: left whole)."""
        return self.representation_.balance

    @property
    def balance_rule_(self):
        """The named balance rule applied (``"dispersion"`` or ``"worth-median"``), or None."""
        return self.representation_.rule

    @property
    def variables_(self) -> dict:
        """Modality -> its number of variables V (each a categorical of its own), or None."""
        return self.representation_.variables

    @property
    def features_(self) -> dict:
        """Modality -> the features of a balanced modality's virtual observation, or None."""
        return self.representation_.features

    @property
    def labels_(self) -> np.ndarray:
        """The most probable category of each training object."""
        self._check_fitted()
        return self.training_argmax_

    def _json_params(self) -> dict:
        """The constructor parameters as JSON values (a Generator ``random_state`` becomes None: see ``seed_``)."""
        def plain(v):
            if isinstance(v, Mapping):
                return {str(k): plain(x) for k, x in v.items()}
            if is_int(v):
                return int(v)
            if is_real(v):
                return float(v)
            return v

        p = self.get_params(deep=False)
        out = {k: plain(v) for k, v in p.items()}
        out["representation"] = resolve_representation(p["representation"]).to_json()
        out["hyper_prior"] = [plain(x) for x in p["hyper_prior"]]
        out["random_state"] = int(p["random_state"]) if is_int(p["random_state"]) else None
        out["resample_hyper"] = bool(p["resample_hyper"])
        return out

    # --------------------------------------------------------------------- fit
    def _check_params(self, dataset, n_chains, n_jobs, progress) -> _FitConfig:
        hp = self.hyper_prior
        if isinstance(hp, (str, bytes)) or not isinstance(hp, Sequence) or len(hp) != 2:
            raise InputError(f"hyper_prior must be a pair (shape, rate), got {hp!r}")
        mods = dataset.modalities
        settings = dataset.settings or {}
        return _FitConfig(
            n_iter=check_int("n_iter", self.n_iter, minimum=1),
            lam=check_positive("lam", self.lam, maximum=MAX_PARAMETER),
            gamma=check_positive("gamma", self.gamma, maximum=MAX_PARAMETER),
            hyper=(check_positive("hyper_prior[0]", hp[0], maximum=MAX_PARAMETER),
                   check_positive("hyper_prior[1]", hp[1], maximum=MAX_PARAMETER)),
            weights=per_modality("weights", self.weights, mods, settings, "weight"),
            alpha0=per_modality("alpha0", self.alpha0, mods, settings, "alpha0"),
            split_merge=check_int("split_merge", self.split_merge, minimum=0, maximum=10**6),
            n_chains=check_int("n_chains", n_chains, minimum=1),
            n_jobs=_check_n_jobs(n_jobs, n_chains),
            progress=bool(progress),
        )

    def _fit_rng(self):
        """(seed, generator) of a fit: an int ``random_state`` is the seed; else one is drawn from it."""
        rs = self.random_state
        if is_int(rs):
            return int(rs), check_random_state(rs)
        seed = spawn_seed(check_random_state(rs))
        return seed, np.random.default_rng(seed)

    def fit(self, X, y=None, *, n_chains: int = 1, n_jobs=None, progress: bool = False) -> "MHDP":
        """Fit the representation, then run the collapsed Gibbs sampler.

        Parameters
        ----------
        X : Dataset, mapping, array or path
            Training objects: a :class:`~mhdp.data.Dataset`, a mapping
            modality -> (J, d_m) counts, a (J, d) array of counts (one
            modality ``"x"``) or a dataset folder (:func:`mhdp.data.load_dataset`).
        y : array of shape (J,), optional
            The objects' integer labels (-1 = none), kept as
            ``training_labels_`` (they do not steer the fit).
        n_chains : int, default=1
            Independent training chains; chain ``c`` is seeded with
            ``SeedSequence([seed_, c])`` and the one with the highest mean log
            joint over its last ``max(1, n_iter // 10)`` sweeps is kept
            (1: the single chain seeded by ``seed_``).
        n_jobs : int or None
            Chains run at a time, in threads (None: ``min(n_chains, cores)``;
            -1: all cores). The result does not depend on it.
        progress : bool, default=False
            Show a progress bar.

        Returns
        -------
        self
        """
        dataset = _as_dataset(X, y)
        rep = resolve_representation(self.representation)
        cfg = self._check_params(dataset, n_chains, n_jobs, progress)
        seed, rng = self._fit_rng()
        mods = dataset.modalities
        fitted, counts, run = rep.fit(dataset, rng, lambda c, t, v, cs: self._pilot(c, t, v, cs, cfg, rng))
        tot = sum(counts[m].sum(axis=1) for m in mods)
        if np.any(tot == 0):
            j = int(np.flatnonzero(tot == 0)[0])
            raise InputError(f"object {dataset.object_ids[j]!r} has no features after resampling")
        n_tok = int(tot.sum())
        n_chains = cfg.n_chains
        n_jobs = min(cfg.n_jobs, n_chains)
        _check_fit_memory(n_tok, n_jobs)
        cfg = dataclasses.replace(cfg, variables=fitted.variables)
        wvec = np.array([cfg.weights[m] for m in mods], dtype=np.float64)
        avec = np.array([cfg.alpha0[m] for m in mods], dtype=np.float64)
        mats, wvec, avec = _state_inputs([counts[m] for m in mods], mods, wvec, avec, cfg.variables)
        # the "worth-median" pilot ran on these very counts from a copy of this stream, and scaled nothing: its
        # sweeps are this fit's first sweeps, bit for bit, so the fit goes on from them
        if run is not None and n_chains == 1 and run.n_iter <= cfg.n_iter:
            st, rng = run.state, run.rng
            lam, gamma, traces = self._run_sweeps(st, rng, cfg, start=run)
            chains = [(st.categories(), lam, gamma, traces, int(st.total_tables[0]))]
            del st
        elif n_chains == 1:
            st = TrainState.from_counts(mats, wvec, avec, rng)
            lam, gamma, traces = self._run_sweeps(st, rng, cfg)
            chains = [(st.categories(), lam, gamma, traces, int(st.total_tables[0]))]
            del st
        else:
            chains = self._run_chains(seed, mats, wvec, avec, cfg, n_jobs)
        finals = np.array([c[3][0][-1] for c in chains])
        tail = max(1, cfg.n_iter // 10)
        scores = np.array([float(np.mean(c[3][0][-tail:])) for c in chains])
        best = int(np.argmax(scores))
        (cat, lam, gamma, traces, n_tables) = chains[best]
        argmaxes = [np.argmax(c[0][2], axis=1) for c in chains]
        self.n_chains_ = n_chains
        self.best_chain_ = best
        self.chain_log_joint_ = finals
        self.chain_score_ = scores
        self.chain_ari_ = _mean_pairwise_ari(argmaxes)

        self.seed_ = seed
        self.modalities_ = tuple(mods)
        self.dims_ = {m: int(counts[m].shape[1]) for m in mods}
        self.weights_ = dict(cfg.weights)
        self.alpha0_ = dict(cfg.alpha0)
        self.representation_ = fitted
        self.lam_ = float(lam)
        self.gamma_ = float(gamma)
        self.category_counts_, self.category_tables_, self.category_posterior_ = cat
        self.log_joint_, self.lam_trace_, self.gamma_trace_ = traces
        self.n_tables_ = n_tables
        self.object_ids_ = list(dataset.object_ids)
        self.training_labels_ = None if dataset.labels is None else np.asarray(dataset.labels, dtype=np.int64).copy()
        self.actions_ = None if dataset.actions is None else {a: list(v) for a, v in dataset.actions.items()}
        self.training_counts_ = {m: counts[m].copy() for m in mods}
        self.temper_ = {m: 1.0 for m in mods}
        self._finish()
        return self

    def _pilot(self, counts, target, variables, copy_stream, cfg, rng):
        """The representation's pilot fit: a quarter of the sweeps (at least 20) of ``counts`` scaled down to
        ``target``, with the modalities' ``variables``; from a copy of the fit's stream when ``copy_stream`` (so
        that the fit may go on from it). Returns the training argmax and the :class:`_PilotRun`."""
        mods = list(counts)
        mats = [round_to_total(counts[m], target[m], up=False) if m in target else counts[m] for m in mods]
        pilot = dataclasses.replace(cfg, n_iter=max(20, cfg.n_iter // 4), variables=variables)
        _check_fit_memory(int(sum(int(np.asarray(x).sum()) for x in mats)), 1, what="the balancing's pilot fit")
        rng = copy.deepcopy(rng) if copy_stream else rng
        wvec = np.array([cfg.weights[m] for m in mods], dtype=np.float64)
        avec = np.array([cfg.alpha0[m] for m in mods], dtype=np.float64)
        st = TrainState.from_counts(*_state_inputs(mats, mods, wvec, avec, variables), rng)
        lam, gamma, traces = self._run_sweeps(st, rng, pilot)
        run = _PilotRun(st, rng, pilot.n_iter, lam, gamma, traces)
        return run.argmax(), run

    def temper(self, temperature="labels") -> "MHDP":
        """Flatten the emissions for recognition and the information gain: a step after the fit.

        Each category's emissions of modality m become ``theta ** tau^m``
        (renormalised per categorical), so that a feature of m tells less;
        training is untouched. The model takes an object's features as
        independent draws, and measurements that move together then look like
        more evidence than they are.

        Parameters
        ----------
        temperature : "labels", float, dict or None, default="labels"
            ``"labels"``: per modality, the largest temperature within one
            standard error of the best leave-one-out log score of the training
            labels (:func:`mhdp.labels.fit_temperature`). A float in (0, 1] for
            every modality, a dict modality -> tau (the others 1), or None
            (no tempering).

        Returns
        -------
        self
        """
        self._check_fitted()
        mods = self.modalities_
        if temperature is None:
            tau = {m: 1.0 for m in mods}
        elif isinstance(temperature, str):
            if temperature != "labels":
                raise InputError(f"temperature must be 'labels', a number in (0, 1], a per-modality dict or None, "
                                 f"got {temperature!r}")
            if self.training_labels_ is None or not np.any(self.training_labels_ >= 0):
                raise InputError("temper('labels') needs the training objects' labels (labels.csv or y), and the "
                                 "model has none")
            self.temper_ = {m: 1.0 for m in mods}
            self._finish()
            tau = fit_temperature(self)
        else:
            check_known_modalities("temperature", temperature, mods)
            tau = {}
            for m in mods:
                x = temperature.get(m, 1.0) if isinstance(temperature, Mapping) else temperature
                if not is_real(x) or isinstance(x, bool) or not 0.0 < float(x) <= 1.0:
                    raise InputError(f"temperature[{m!r}] must be a number in (0, 1], got {x!r}")
                tau[m] = float(x)
        self.temper_ = tau
        self._finish()
        return self

    # ------------------------------------------------- scikit-learn methods
    def fit_predict(self, X, y=None, **fit_params) -> np.ndarray:
        """Fit, then return the most probable category of each training object (``labels_``)."""
        return self.fit(X, y, **fit_params).labels_

    def predict_proba(self, X, *, n_samples: int = 1000, random_state=0) -> np.ndarray:
        """P(k | X_j) of new objects, shape (J, C+1) (the last column a not-yet-seen category).

        ``X`` as in :meth:`fit`, with the model's modalities or a subset of
        them; a modality whose row is all zeros for an object counts as
        unobserved for that object. Recognition as :meth:`recognize_batch`.
        """
        ds = self._new_objects(X)
        obs = [{m: ds.counts[m][j] for m in ds.modalities if ds.counts[m][j].sum() > 0}
               for j in range(len(ds.object_ids))]
        recs = self.recognize_batch(obs, n_samples, random_state=random_state)
        return np.stack([r.posterior for r in recs])

    def predict(self, X, **kwargs) -> np.ndarray:
        """The most probable category of new objects (``n_categories_`` = not yet seen); see :meth:`predict_proba`."""
        return np.argmax(self.predict_proba(X, **kwargs), axis=1)

    def score(self, X, y=None, *, n_samples: int = 1000, random_state=0) -> float:
        """The adjusted Rand index of :meth:`predict` against ``y`` when given (labels -1 left out), else the
        mean log predictive probability per feature of the objects' histograms under their category posterior."""
        from sklearn.metrics import adjusted_rand_score

        ds = self._new_objects(X, y)
        proba = self.predict_proba(ds, n_samples=n_samples, random_state=random_state)
        if ds.labels is not None:
            keep = np.asarray(ds.labels) >= 0
            if not np.any(keep):
                raise InputError("score: no object has a label (all -1)")
            return float(adjusted_rand_score(np.asarray(ds.labels)[keep], np.argmax(proba, axis=1)[keep]))
        total, n = 0.0, 0
        for m in ds.modalities:
            c = np.asarray(ds.counts[m], dtype=np.float64)
            total += float(np.sum(c * np.log(proba @ self.emissions_[m])))
            n += float(c.sum())
        return total / max(n, 1.0)

    def _new_objects(self, X, y=None) -> Dataset:
        self._check_fitted()
        ds = _as_dataset(X, y)
        unknown = [m for m in ds.modalities if m not in self.dims_]
        if unknown:
            raise InputError(f"unknown modality {unknown[0]!r}; the model has {list(self.modalities_)}")
        for m in ds.modalities:
            if ds.counts[m].shape[1] != self.dims_[m]:
                raise InputError(f"modality {m!r} has {ds.counts[m].shape[1]} bins, the model {self.dims_[m]}")
        return ds

    def _run_chains(self, seed, mats, wvec, avec, cfg, n_jobs):
        """``n_chains`` independent chains, ``n_jobs`` at a time in threads; one result per chain, in order.

        Chain ``c`` draws everything (token order, sweeps) from
        ``default_rng(SeedSequence([seed, c]))``, so its result does not depend
        on ``n_jobs`` or on the order in which the chains finish.
        """
        import threading
        from concurrent.futures import ThreadPoolExecutor

        bar = None
        if cfg.progress:
            from ._progress import tqdm

            bar = tqdm(total=cfg.n_chains * cfg.n_iter, desc=f"Gibbs sweeps ({cfg.n_chains} chains)", unit="sweep",
                       leave=False, disable=None)
        lock = threading.Lock()

        def tick(st):
            if bar is not None:
                with lock:
                    bar.update(1)

        def one(c):
            rng = np.random.default_rng(np.random.SeedSequence([seed, c]))
            st = TrainState.from_counts(mats, wvec, avec, rng)
            lam, gamma, traces = self._run_sweeps(st, rng, cfg, tick=tick)
            return st.categories(), lam, gamma, traces, int(st.total_tables[0])

        try:
            if n_jobs == 1:
                return [one(c) for c in range(cfg.n_chains)]
            with ThreadPoolExecutor(max_workers=n_jobs) as ex:
                return list(ex.map(one, range(cfg.n_chains)))
        finally:
            if bar is not None:
                bar.close()

    def _run_sweeps(self, st, rng, cfg, tick=None, start=None):
        """``n_iter`` sweeps (and concentration updates); returns the final lam, gamma and the traces.

        ``tick(st)``, when given, is called after each sweep (and no progress bar is shown). ``start``, a
        :class:`_PilotRun` of ``st`` and ``rng``, holds the first sweeps already run: the others follow.
        """
        lam, gamma = cfg.lam, cfg.gamma
        trace = np.empty(cfg.n_iter)
        lam_trace = np.empty(cfg.n_iter)
        gamma_trace = np.empty(cfg.n_iter)
        done = 0
        if start is not None:
            done, lam, gamma = start.n_iter, start.lam, start.gamma
            for out, part in zip((trace, lam_trace, gamma_trace), start.traces):
                out[:done] = part
        bar = None
        if cfg.progress and tick is None:
            from ._progress import tqdm

            bar = tqdm(total=cfg.n_iter, initial=done, desc="Gibbs sweeps", unit="sweep", leave=False, disable=None)
        try:
            for i in range(done, cfg.n_iter):
                st.sweep(rng, lam, gamma, split_merge=cfg.split_merge)
                if self.resample_hyper:
                    lam, gamma = st.resample_concentrations(rng, lam, gamma, *cfg.hyper)
                trace[i] = st.log_joint(lam, gamma)
                lam_trace[i] = lam
                gamma_trace[i] = gamma
                if tick is not None:
                    tick(st)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(categories=st.n_categories, tables=int(st.total_tables[0]), refresh=False)
        finally:
            if bar is not None:
                bar.close()
        return lam, gamma, (trace, lam_trace, gamma_trace)

    def _finish(self):
        """Derive emission matrices from the stored category counts."""
        mods = self.modalities_
        dims = np.array([self.dims_[m] for m in mods])
        off = np.concatenate([[0], np.cumsum(dims)])
        C = self.category_counts_.shape[0]
        self.n_categories_ = int(C)
        self.training_argmax_ = np.argmax(self.category_posterior_, axis=1).astype(np.int64)
        variables = self.variables_
        temper = self.temper_
        em, raw = {}, {}
        for i, m in enumerate(mods):
            v = variables.get(m) or 1  # one categorical per variable, over b = d / V bins each
            b = int(dims[i]) // v
            cnt = np.maximum(self.category_counts_[:, off[i] : off[i + 1]], 0.0).reshape(C, v, b)
            a0 = self.alpha0_[m]
            e = np.empty((C + 1, dims[i]))
            e[:C] = ((cnt + a0) / (cnt.sum(axis=2, keepdims=True) + b * a0)).reshape(C, dims[i])
            e[C] = 1.0 / b
            raw[m] = e
            em[m] = temper_emissions(e, float(temper.get(m, 1.0)), variables.get(m))
        self.emissions_ = em
        # the categories' predictive means before any temperature (what the histograms' overdispersion is measured
        # against: mhdp.active.effective_features)
        self._emission_means = raw
        self._bin_offset = off
        self._theta = np.concatenate([em[m] for m in mods], axis=1)
        self._log_theta = np.log(self._theta)
        self._prior = np.concatenate([self.category_tables_.astype(np.float64), [self.gamma_]])
        self._bin_mod = np.repeat(np.arange(len(mods)), dims).astype(np.int64)
        self._wvec = np.array([self.weights_[m] for m in mods], dtype=np.float64)

    def _check_fitted(self):
        if not hasattr(self, "emissions_"):
            raise NotFittedModelError("this MHDP is not fitted yet: call fit(dataset) or MHDP.load(path)")

    # -------------------------------------------------------------- recognise
    def prepare_observation(self, observation: Mapping, random_state=None, resample: bool = True) -> dict:
        """Validate a new object's observation and resample it to the model's N^m.

        Resample an object once and pass the result on with ``resample=False``
        when it is recognised from several subsets of its modalities (as the
        active-perception protocol does): otherwise every recognition sees a
        different resampled histogram.

        Returns
        -------
        dict
            Modality -> (d_m,) int64 counts.
        """
        self._check_fitted()
        rng = check_random_state(random_state)
        # balanced modalities: scaled down to the total, never inflated (deterministic, so idempotent)
        return self.representation_.transform(validate_observation(observation, self.dims_), rng, resample)

    def _tokens(self, observation, rng, resample: bool, max_tokens=None):
        if isinstance(observation, Mapping) and not observation:  # nothing observed yet: the prior (see recognize)
            return np.zeros(0, np.int64), ()
        obs = self.prepare_observation(observation, rng, resample)
        if max_tokens is not None:
            n = sum(int(c.sum()) for c in obs.values())
            if n > max_tokens:
                raise InputError(
                    f"an observation of {n} features is too large to recognise here (at most {max_tokens} with "
                    f"these settings, {_resources.describe_budget()}): resample it to fewer features "
                    "(mhdp.data.resample_counts, or a model fitted with resample=N^m) or use fewer chains")
        toks = []
        for i, m in enumerate(self.modalities_):
            if m not in obs:
                continue
            c = obs[m]
            toks.append(np.repeat(self._bin_offset[i] + np.arange(c.shape[0]), c))
        tok = np.concatenate(toks).astype(np.int64) if toks else np.zeros(0, np.int64)
        rng.shuffle(tok)
        used = tuple(m for m in self.modalities_ if m in obs and obs[m].sum() > 0)
        return tok, used

    def recognize(
        self,
        observation: Mapping[str, np.ndarray],
        n_samples: int = 1000,
        *,
        burn_in: int = 100,
        thin: int = 1,
        n_chains: int = 1,
        resample: bool = True,
        random_state=None,
    ) -> Recognition:
        """Category posterior of a new object from any subset of its modalities.

        This is the model's own recognition (equation 3, the paper's): the
        histograms as given, resampled / balanced by the fitted
        representation. Active perception recognises through
        :class:`mhdp.active.ActivePerception` with its
        :class:`~mhdp.active.RecognitionSettings` (calibrated histograms,
        5,000 samples over 4 chains by default): ``ActivePerception(model).recognize``
        is the posterior that ``plan``, a :class:`~mhdp.session.Session` and
        ``mhdp recognize`` report for the same seed.

        The training state is kept fixed (the paper fixes the training latent
        variables): the emissions and the table counts M_k of the categories
        stay as learned, and only the new object's tables and their dishes are
        sampled. A table may take a not-yet-seen category (weight gamma,
        uniform emission); its mass is the last entry.

        Parameters
        ----------
        observation : mapping
            Modality name -> (d_m,) counts; modalities left out are unobserved.
            An empty mapping (nothing observed yet) gives the prior of a new
            object's category: each sample is the dish of its first table,
            drawn from P(k) = M_k / (M + gamma) (a new category:
            gamma / (M + gamma)) as a one-hot row, so that the information
            gain of a first action is I(k; X^a) under that prior.
        n_samples : int, default=1000
            Posterior samples kept (in total, over all chains).
        burn_in : int, default=100
            Sweeps discarded at the start of each chain.
        thin : int, default=1
            Keep one sweep in ``thin``.
        n_chains : int, default=1
            Independent chains (samples are split evenly between them).
        resample : bool, default=True
            Resample each histogram to the model's N^m first (when set).
        random_state : None, int or numpy.random.Generator

        Returns
        -------
        Recognition
        """
        return self.recognize_batch([observation], n_samples, burn_in=burn_in, thin=thin, n_chains=n_chains, resample=resample, random_state=random_state)[0]

    def recognize_batch(
        self,
        observations: Sequence[Mapping[str, np.ndarray]],
        n_samples: int = 1000,
        *,
        burn_in: int = 100,
        thin: int = 1,
        n_chains: int = 1,
        resample: bool = True,
        random_state=None,
    ) -> list:
        """:meth:`recognize` for many objects at once, their chains run in parallel threads.

        The result does not depend on the number of threads; object ``i``
        gets the same samples as ``recognize`` would with the generator in
        the state reached after the objects before it.
        """
        self._check_fitted()
        if isinstance(observations, (Dataset, Mapping)) or not isinstance(observations, Sequence):
            raise InputError("recognize_batch takes a list of observations (modality -> counts), got "
                             f"{type(observations).__name__}; for a dataset of new objects use predict_proba")
        n_samples = check_int("n_samples", n_samples, minimum=1)
        burn_in = check_int("burn_in", burn_in, minimum=0, maximum=MAX_BURN_IN)
        thin = check_int("thin", thin, minimum=1, maximum=MAX_THIN)
        n_chains = check_int("n_chains", n_chains, minimum=1)
        if n_samples % n_chains:
            raise InputError(f"n_samples ({n_samples}) must be a multiple of n_chains ({n_chains})")
        rng = check_random_state(random_state)
        per = n_samples // n_chains
        C1 = self._theta.shape[0]
        observations = list(observations)
        budget = _resources.memory_budget()
        room = budget - 8 * C1 * n_samples * len(observations)
        if room < 0:
            raise InputError(
                f"{n_samples} samples of {C1} categories for {len(observations)} object(s) need "
                f"{_resources.gib(8 * C1 * n_samples * len(observations))} of memory, more than "
                f"{_resources.describe_budget()}: lower n_samples (or recognise fewer objects at once)")
        toks, used, seeds = [], [], []
        for obs in observations:
            t, u = self._tokens(obs, rng, resample, max_tokens=room // (_REC_BYTES_PER_TOKEN * n_chains))
            room -= t.shape[0] * _REC_BYTES_PER_TOKEN * n_chains
            toks.extend([t] * n_chains)
            used.append(u)
            seeds.extend(int(s) for s in rng.integers(0, _U32, size=n_chains))
        # chains of objects with features go to the kernel; an object with none is its prior (below)
        run = [c for c, t in enumerate(toks) if t.shape[0] > 0]
        lens = np.array([toks[c].shape[0] for c in run], dtype=np.int64)
        obj_start = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        tok = np.concatenate([toks[c] for c in run]) if run else np.zeros(0, np.int64)
        out = np.zeros((len(toks), per, C1))
        ran = np.zeros((len(run), per, C1))
        try:
            if run:
                _recognize.recognize_many(
                    np.array([seeds[c] for c in run], dtype=np.int64), obj_start, tok, self._bin_mod, self._wvec,
                    self._theta, self._log_theta, self._prior, float(self.lam_), burn_in, per, thin, ran,
                )
            out[run] = ran
        except (MemoryError, SystemError):  # a chain's arrays did not fit after all (numba's threads say SystemError)
            need = 8 * C1 * n_samples * len(observations) + int(lens.sum()) * _REC_BYTES_PER_TOKEN
            raise InputError(
                f"recognising {len(observations)} object(s) of {int(lens.sum()) // n_chains} features "
                f"({n_chains} chains, {n_samples} samples) ran out of memory (about {_resources.gib(need)} estimated, "
                f"{_resources.describe_budget()}): lower n_samples or n_chains, or resample the observation to "
                f"fewer features") from None
        prior = self._prior / self._prior.sum()
        for c, t in enumerate(toks):
            if t.shape[0] == 0:  # no feature yet: each sample is the dish of the object's first table, drawn from
                # its prior M_k / (M + gamma) (a one-hot P(k | X_j), as an object of one table has)
                out[c, np.arange(per), np.random.default_rng(seeds[c]).choice(C1, size=per, p=prior)] = 1.0
        res = []
        for i, u in enumerate(used):
            smp = out[i * n_chains : (i + 1) * n_chains].reshape(n_samples, C1)
            res.append(Recognition(posterior=smp.mean(axis=0), samples=smp, modalities=u, n_chains=n_chains))
        return res

    # ------------------------------------------------------- cross-modal
    def predict_modality(self, observation, modality: str, n_samples: int = 1000, random_state=None, **kwargs) -> np.ndarray:
        """Predictive distribution over the bins of ``modality`` given the observed ones.

        The mean over posterior samples of ``pi @ emissions_[modality]``
        (for a modality of V variables each variable's block sums to one).
        """
        self._check_fitted()
        if modality not in self.emissions_:
            raise InputError(f"unknown modality {modality!r}; the model has {list(self.modalities_)}")
        rec = self.recognize(observation, n_samples, random_state=random_state, **kwargs)
        return rec.samples.mean(axis=0) @ self.emissions_[modality]

    def sample_modality(self, observation, modality: str, n_features: int | None = None, random_state=None, n_samples: int = 1000, **kwargs) -> np.ndarray:
        """Draw a histogram of ``n_features`` features of an unobserved modality (cross-modal inference).

        A posterior sample pi is drawn, then the counts from
        Multinomial(n_features, pi @ emissions_[modality]). ``n_features``
        defaults to the model's N^m. For a modality of several variables
        (``variables_``) each variable's block is drawn on its own
        (:meth:`emission_blocks`: one feature per variable by default).
        """
        self._check_fitted()
        rng = check_random_state(random_state)
        if modality not in self.emissions_:
            raise InputError(f"unknown modality {modality!r}; the model has {list(self.modalities_)}")
        if n_features is None:
            n_features = self.n_features(modality)
        rec = self.recognize(observation, n_samples, random_state=rng, **kwargs)
        pi = rec.samples[rng.integers(rec.samples.shape[0])]
        parts = []
        for e, n in self.emission_blocks(modality, n_features):
            p = pi @ e
            parts.append(rng.multinomial(int(n), p / p.sum()))
        return np.concatenate(parts)

    def emission_blocks(self, modality: str, n_features: int | None = None) -> list:
        """The independent categorical parts of a modality's emissions, with the features each part yields.

        ``[(emissions_[modality], n_features)]`` for an ordinary modality;
        for a modality of V variables (``variables_``), one ``(C+1, d / V)``
        block per variable, each yielding ``max(1, round(n_features / V))``
        features (one each at the default ``n_features``, N^m = V). A virtual
        observation of the modality is one multinomial draw per part (what
        the information gain and :meth:`sample_modality` draw).
        """
        self._check_fitted()
        if modality not in self.emissions_:
            raise InputError(f"unknown modality {modality!r}; the model has {list(self.modalities_)}")
        n = self.n_features(modality) if n_features is None else int(n_features)
        v = self.variables_.get(modality)
        per = max(1, int(round(n / v))) if v else n
        return [(e, per) for e in variable_blocks(self.emissions_[modality], v)]

    def n_features(self, modality: str) -> int:
        """N^m: features a modality yields (its resample count, else the training median)."""
        self._check_fitted()
        if self.resample_.get(modality) is not None:
            return int(self.resample_[modality])
        if self.features_.get(modality) is not None:
            return int(self.features_[modality])
        tot = self.training_counts_[modality].sum(axis=1)
        tot = tot[tot > 0]
        return int(np.median(tot)) if tot.size else 0

    # ----------------------------------------------------------- model files
    def save(self, path) -> Path:
        """Write the model to ``path`` (``.npz`` + JSON metadata), atomically.

        The file holds only numeric arrays and a JSON string: it is read with
        ``allow_pickle=False``. It records the constructor parameters, the
        seed of the fit and the fitted representation, so that ``load`` gives
        back the same model and ``MHDP(**params).fit(data)`` refits it. A
        model whose state is not finite or not consistent is refused
        (:class:`mhdp.errors.InputError`), so a saved file always loads.
        """
        self._check_fitted()
        path = Path(path)
        rep = self.representation_
        one = self.n_chains_ == 1
        meta = {
            "format": _modelfile.FORMAT,
            "format_version": _modelfile.FORMAT_VERSION,
            "mhdp_version": __version__,
            "params": self._json_params(),
            "seed": self.seed_,
            "modalities": list(self.modalities_),
            "dims": self.dims_,
            "weights": self.weights_,
            "alpha0": self.alpha0_,
            "representation": {"resample": rep.resample, "balance": rep.balance, "variables": rep.variables,
                               "features": rep.features, "rule": rep.rule},
            "temper": {m: float(self.temper_[m]) for m in self.modalities_},
            "lam": self.lam_,
            "gamma": self.gamma_,
            "n_tables": self.n_tables_,
            "object_ids": self.object_ids_,
            "actions": self.actions_,
            "chains": {"n_chains": int(self.n_chains_), "best": int(self.best_chain_),
                       "ari": None if one else float(self.chain_ari_),
                       "log_joint": [float(x) for x in self.chain_log_joint_],
                       "score": [float(x) for x in self.chain_score_]},
        }
        arrays = {
            "category_counts": self.category_counts_,
            "category_tables": self.category_tables_,
            "category_posterior": self.category_posterior_,
            "log_joint": self.log_joint_,
            "lam_trace": self.lam_trace_,
            "gamma_trace": self.gamma_trace_,
        }
        for m in self.modalities_:
            arrays[_modelfile.TRAINING + m] = self.training_counts_[m]
        if self.training_labels_ is not None:
            arrays[_modelfile.LABELS] = np.asarray(self.training_labels_, dtype=np.int64)

        def refuse(msg):
            raise InputError(f"cannot save {path}: {msg}")

        try:
            checked = _modelfile.check_meta(json.loads(json.dumps(meta)), refuse, self._param_names())
            arrays = {k: np.asarray(v) for k, v in arrays.items()}
            _modelfile.check_shapes(checked, {k: (a.shape, a.dtype) for k, a in arrays.items()}, refuse)
            _modelfile.check_values(checked, arrays, refuse)
            text = json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as exc:
            refuse(f"the model's settings are not JSON numbers and strings ({exc})")
        _modelfile.check_sizes(text, arrays, refuse)
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"cannot write {path}: no such directory {parent}")
        buf = _stdio.BytesIO()
        np.savez_compressed(buf, meta=np.array(text), **arrays)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def _param_names(cls) -> dict:
        """Constructor parameter -> default."""
        return cls().get_params(deep=False)

    @classmethod
    def load(cls, path) -> "MHDP":
        """Read a model written by :meth:`save`.

        A model file is input from someone else: only the known members of
        the ``.npz`` are read (no pickles, sizes checked before anything is
        decompressed), and every array's shape, dtype and values are checked
        against the metadata and each other before anything reaches a
        compiled kernel (:mod:`mhdp._modelfile`). Any problem raises
        :class:`mhdp.errors.ModelFileError`.
        """
        meta, arrays = _modelfile.read(path, cls._param_names())
        model = cls(**meta["params"])
        model.modalities_ = tuple(meta["modalities"])
        model.dims_ = dict(meta["dims"])
        model.weights_ = dict(meta["weights"])
        model.alpha0_ = dict(meta["alpha0"])
        model.representation_ = FittedRepresentation(**meta["representation"])
        model.temper_ = dict(meta["temper"])
        model.lam_ = meta["lam"]
        model.gamma_ = meta["gamma"]
        model.n_tables_ = meta["n_tables"]
        model.object_ids_ = list(meta["object_ids"])
        model.actions_ = meta["actions"]
        model.seed_ = meta["seed"]
        model.category_counts_ = arrays["category_counts"]
        model.category_tables_ = arrays["category_tables"]
        model.category_posterior_ = arrays["category_posterior"]
        model.log_joint_ = arrays["log_joint"]
        model.lam_trace_ = arrays["lam_trace"]
        model.gamma_trace_ = arrays["gamma_trace"]
        model.training_counts_ = {m: arrays[_modelfile.TRAINING + m] for m in model.modalities_}
        model.training_labels_ = arrays.get(_modelfile.LABELS)
        ch = meta["chains"]
        model.n_chains_, model.best_chain_ = ch["n_chains"], ch["best"]
        model.chain_ari_ = float("nan") if ch["ari"] is None else ch["ari"]
        model.chain_log_joint_ = np.array(ch["log_joint"], dtype=np.float64)
        model.chain_score_ = np.array(ch["score"], dtype=np.float64)
        model._finish()
        return model
