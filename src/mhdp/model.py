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
import warnings
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from sklearn.base import BaseEstimator

from . import _recognize
from ._gibbs import TrainState
from ._validation import check_int, check_positive, check_random_state, check_real, is_int, is_real, normalize_actions, spawn_seed
from ._version import __version__
from .errors import InputError, ModelFileError
from ._balance import (BALANCE_RULES, alpha0_ml, balance_targets, dispersion_targets, one_per_variable, round_to_total,
                       temper_emissions, variable_blocks)
from .data import Dataset, resample_counts, validate_observation
from .util import atomic_write_bytes

__all__ = ["MHDP", "Recognition", "FORMAT_VERSION", "MAX_PARAMETER"]

#: Version of the model file format written by :meth:`MHDP.save` (1: before ``seed`` and ``log_joint``).
FORMAT_VERSION = 5
#: Largest accepted lam, gamma, alpha0 and weight (larger values overflow the sampler's products).
MAX_PARAMETER = 1e6
_U32 = 2**32 - 1
#: Built-in per-modality defaults, used when neither the caller nor ``modalities.toml`` sets them.
_MODALITY_DEFAULTS = {"weight": 1.0, "alpha0": 2.0, "resample": None}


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


def _check_known_modalities(name, value, mods) -> None:
    """A per-modality dict ``value`` of setting ``name`` names only modalities of ``mods`` (raises InputError)."""
    if isinstance(value, Mapping):
        unknown = set(value) - set(mods)
        if unknown:
            raise InputError(f"{name} names unknown modalities {sorted(map(str, unknown))}; the data has {list(mods)}")


def _per_modality(name, value, mods, settings, key):
    """One setting per modality: the caller's ``value`` (a number for all modalities or a dict per
    modality) where given, else the dataset's ``modalities.toml`` (``settings[m][key]``), else
    :data:`_MODALITY_DEFAULTS`. Validated: weights and alpha0 positive and at most
    :data:`MAX_PARAMETER`, resample an integer >= 1 or None."""
    _check_known_modalities(name, value, mods)
    out = {}
    for m in mods:
        if isinstance(value, Mapping) and m in value:
            v = value[m]
        elif value is not None and not isinstance(value, Mapping):
            v = value
        else:
            v = (settings.get(m) or {}).get(key, _MODALITY_DEFAULTS[key])
        if key == "resample":
            out[m] = None if v is None else check_int(f"{name}[{m!r}]", v, minimum=1)
        else:
            out[m] = check_positive(f"{name}[{m!r}]", v, maximum=MAX_PARAMETER)
    return out


def _resolve_variables(value, dataset, resample) -> dict:
    """``MHDP(variables=...)`` per modality: V >= 2 or None (see the class docstring); raises InputError."""
    mods = dataset.modalities
    settings = dataset.settings or {}
    if not (value is None or value == "auto" or is_int(value) or isinstance(value, Mapping)):
        raise InputError(f"variables must be 'auto', None, a number of variables or a per-modality dict, got {value!r}")
    _check_known_modalities("variables", value, mods)
    out = {}
    for m in mods:
        d = int(dataset.counts[m].shape[1])
        v = value.get(m, "auto") if isinstance(value, Mapping) else value
        if v == "auto":
            v = (settings.get(m) or {}).get("variables")
            if v is None:
                out[m] = None if resample[m] is not None else one_per_variable(dataset.counts[m])
                continue
        if v is None:
            out[m] = None
            continue
        v = check_int(f"variables[{m!r}]", v, minimum=1, maximum=d)
        if d % v:
            raise InputError(f"modality {m!r}: {v} variables do not divide its {d} bins into equal blocks")
        if v > 1 and resample[m] is not None:
            raise InputError(f"modality {m!r} has {v} variables and cannot be resampled (resampling would break its "
                             "one feature per variable): drop its resample setting or set variables to 1")
        out[m] = v if v > 1 else None
    return out


def _check_temper(value, dataset):
    """``temper`` checked before the fit: ``"labels"`` (the data has labels) or modality -> tau in (0, 1]."""
    mods = dataset.modalities
    if value is None:
        return {m: 1.0 for m in mods}
    if isinstance(value, str):
        if value != "labels":
            raise InputError(f"temper must be None, 'labels', a temperature in (0, 1] or a per-modality dict, "
                             f"got {value!r}")
        if dataset.labels is None or not np.any(np.asarray(dataset.labels) >= 0):
            raise InputError("temper='labels' needs the training objects' labels (labels.csv), and the data has none")
        return "labels"

    def one(name, x):
        x = check_real(name, x)
        if not 0.0 < x <= 1.0:
            raise InputError(f"{name} must be a temperature in (0, 1], got {x!r}")
        return x

    if isinstance(value, Mapping):
        _check_known_modalities("temper", value, mods)
        return {m: one(f"temper[{m!r}]", value.get(m, 1.0)) for m in mods}
    tau = one("temper", value)
    return {m: tau for m in mods}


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
#: Bytes per feature of the training state (token, table and slot arrays, and the token build).
_FIT_BYTES_PER_TOKEN = 40


def _memory_budget() -> int:
    """Memory a fit or a recognition may use: half of the machine's physical memory (8 GiB if unknown)."""
    import os

    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")) // 2
    except (AttributeError, ValueError, OSError):
        return 8 * 2**30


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
    memory than :func:`_memory_budget` allows (InputError, before anything is allocated)."""
    need = n_tok * _FIT_BYTES_PER_TOKEN * n_jobs
    if need > _memory_budget():
        raise InputError(
            f"{n_tok} features would need about {_gib(need)} of memory"
            f"{f' ({n_jobs} chains at a time)' if n_jobs > 1 else ''}{f' for {what}' if what else ''}, more than the "
            f"{_gib(_memory_budget())} allowed: resample the histograms to fewer features (resample=N^m)"
            f"{' or run fewer chains at a time (n_jobs)' if n_jobs > 1 else ''}")


def _gib(nbytes) -> str:
    return f"{nbytes / 2**30:.3g} GiB"


def _check_n_jobs(n_jobs, n_chains) -> int:
    """Chains run at a time: None -> min(n_chains, cores), -1 -> cores, else an int >= 1."""
    import os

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
    resample: dict
    alpha0_ml: bool = False
    n_chains: int = 1
    n_jobs: int = 1
    split_merge: int = 0
    variables: dict = dataclasses.field(default_factory=dict)
    temper: object = None  # "labels" or modality -> tau


class MHDP(BaseEstimator):
    """Multimodal Hierarchical Dirichlet Process with a collapsed Gibbs sampler.

    A scikit-learn estimator: the constructor only stores its parameters
    (``sklearn.base.clone``, ``get_params(deep=True)`` and ``set_params``
    work); they are validated by :meth:`fit`.

    Parameters
    ----------
    n_iter : int, default=200
        Gibbs sweeps over all features and tables.
    lam : float, default=0.1
        Concentration lambda of each object's table process (a new table is
        opened with weight lambda). The defaults (lambda 0.1, gamma 1,
        alpha0 2) were chosen on both the real data of Experiment 1 and the
        synthetic recipe of Experiment 2 (README, "Defaults").
    gamma : float, default=1.0
        Concentration gamma of the dish (category) process.
    alpha0 : float or dict, optional
        Symmetric Dirichlet prior of the emissions: one value for all
        modalities or a dict modality -> value. Modalities it does not set
        take the dataset's ``modalities.toml`` value, else 2.0.
    weights : float or dict, optional
        Modality weight w^m, read the same way (default: ``modalities.toml``,
        else 1). See the module docstring on what weights mean.
    resample : int or dict, optional
        Modality -> N^m: resample every histogram to N^m features before
        fitting and recognition, as the paper does (Experiment 1: v=100,
        as=80, ah=130, h=30). Read the same way (default:
        ``modalities.toml``, else no resampling).
    resample_hyper : bool, default=False
        Resample lambda and gamma after each sweep with the auxiliary-variable
        updates of Escobar & West (1995) and Teh et al. (2006), under
        Gamma(``hyper_prior``) priors.
    hyper_prior : tuple of float, default=(1.0, 1.0)
        Shape and rate of the Gamma priors on lambda and gamma.
    random_state : None, int or numpy.random.Generator
        An int seeds the fit. With None or a Generator an int seed is drawn
        from it first (:func:`mhdp._validation.spawn_seed`); either way the
        seed used is ``seed_`` and is written to the model file.
    progress : bool, default=False
        Show a progress bar while fitting.
    n_chains : int, default=1
        Independent training chains. Chain ``c`` is seeded with
        ``numpy.random.SeedSequence([seed_, c])`` (resampling, when set, is
        done once from ``seed_`` and shared by all chains). The model keeps
        the chain with the highest mean log joint over its last
        ``max(1, n_iter // 10)`` sweeps (the first such chain on ties; a mean
        is more robust than the last value of a noisy trace) and reports the
        agreement between chains (``chain_ari_``). With 1 (the default) the
        fit is the single chain seeded by ``seed_``, as before.
    n_jobs : int or None, default=None
        Chains run at the same time, in threads (the compiled sweeps release
        the GIL). None: ``min(n_chains, os.cpu_count())``; -1: all cores.
        The result does not depend on it.
    balance : "adaptive", "dispersion", "worth-median", "worth", "auto", int, dict or None, default="adaptive"
        Modalities of very different sizes (those without ``resample``), and
        histograms that vary more within a category than multinomial noise.
        ``"auto"``: when the modalities' mean sizes differ tenfold, those above
        the median size are scaled down to it (deterministic largest-remainder
        rounding, :mod:`mhdp._balance`). ``"dispersion"``: the same, but a big
        modality is scaled down only as far as its worth: a pilot fit (a
        quarter of the sweeps) groups the objects, and a modality whose
        histograms vary around their categories like a Dirichlet-multinomial
        of precision c keeps N (1 + c) / (N + c) of its N features per object
        (at least the median size; all of them when they vary no more than
        multinomial noise); with sizes within tenfold it does nothing.
        ``"worth"``: every modality, small ones too, scaled to its worth (no
        floor). ``"worth-median"``: every modality scaled to its worth, but
        none below the median of the modalities' worths. ``"adaptive"``:
        ``"dispersion"`` when the sizes differ tenfold or more, else
        ``"worth-median"``. An int caps every modality, a dict sets a total
        per modality, None leaves the counts alone. Scaled in training and
        for new objects alike, never up.
    split_merge : int, default=20
        Split-merge proposals on the categories after each sweep (Dahl's
        sequentially allocated split-merge, :mod:`mhdp._splitmerge`): the
        Gibbs moves change one table at a time and cannot split a category
        whose objects' features do not repeat within an object, nor merge two
        big ones. 0: Gibbs moves only, as the paper (and the reproductions).
    variables : "auto", None, int or dict, default="auto"
        Modalities made of several variables, each binned on its own and
        giving one feature per object (continuous measurements put in quantile
        bins: V variables of b bins are d = V b bins). One categorical over
        all d bins treats the V features as exchangeable draws and adds to the
        likelihood of every category a term for how its features spread over
        the variables, which rewards merging categories (tens of nats per merge
        at 50-80 variables); with ``variables`` each variable gets a
        categorical of its own over its b bins, in training, recognition and
        the information gain's virtual observations (one feature per
        variable). ``"auto"``: a modality's ``modalities.toml`` ``variables``
        where set, else V when no training object has two features in one of
        V consecutive equal blocks of at least 2 bins, V the largest row total
        (missing measurements allowed), with enough complete objects that
        the shape cannot be chance (:func:`mhdp._balance.one_per_variable`;
        bag-of-features histograms never have it). None: one categorical per modality for all
        (the paper's model; the reproductions). An int V or a dict modality ->
        V sets it (1: one categorical); a dict leaves unlisted modalities to
        ``"auto"``. Such modalities are never balanced or resampled.
    temper : None, "labels", float or dict, default=None
        Likelihood temperatures tau^m in (0, 1] for recognition, the
        information gain and the predictions (not for training): each
        category's emissions are flattened to ``theta ** tau`` (renormalised
        per categorical), so that a feature of modality m tells less. The
        model takes an object's features as independent draws; measurements
        that move together (several measurements of one thing) then look like
        more evidence than they are, and greedy active perception favours the
        modality with the most of them. ``"labels"``: per modality, from the
        leave-one-out log score of the training labels, the largest
        temperature within one standard error of the best
        (:func:`mhdp.labels.fit_temperature`; needs ``labels.csv``).
        A float or a dict (modality -> tau, the others 1) sets them. None:
        no tempering (the paper's model).

    lam, gamma, alpha0 and weights must be finite, positive and at most
    :data:`MAX_PARAMETER` (1e6).

    Attributes
    ----------
    seed_ : int
        The seed the fit used: ``MHDP(random_state=seed_)`` refits it bit for bit.
    modalities_ : tuple of str
    dims_ : dict
        Modality -> number of bins.
    weights_, alpha0_, resample_ : dict
        The per-modality settings the fit used.
    n_categories_ : int
        Number of categories C in the final state.
    category_counts_ : ndarray of shape (C, sum of dims)
        Weighted feature counts per category and bin.
    category_posterior_ : ndarray of shape (J, C)
        P(k | X_j) of equation (3) for the training objects, final state.
    training_argmax_ : ndarray of shape (J,)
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
        (the exact log joint for one common weight; see the module docstring).
        Was called ``log_likelihood_`` (still readable, deprecated).
    lam_trace_, gamma_trace_ : ndarray of shape (n_iter,)
    n_tables_ : int
    object_ids_ : list of str
    training_labels_ : ndarray of shape (J,) or None
        The training objects' labels (``labels.csv``; -1 = none), kept so that
        agreement with them (``mhdp info``) and label-based evaluation
        (:func:`mhdp.protocol.evaluate`, ``reference="labels"``) work after ``load``.
    training_counts_ : dict
        Modality -> (J, d_m) counts the fit saw (after resampling).
    actions_ : dict or None
        Action name -> modalities, from the dataset's ``modalities.toml``
        (used by :class:`mhdp.active.ActivePerception` when none are given).
    temper_ : dict
        Modality -> the likelihood temperature tau^m the emissions were flattened with (1.0: none).
    balance_ : dict
        Modality -> the total its histograms were rounded to (None: left whole), in training and for new objects.
    balance_rule_ : str or None
        The named balance rule the fit applied (``"adaptive"`` resolved to ``"dispersion"`` or ``"worth-median"``;
        None for an int, a dict or None).
    n_chains_ : int
        Number of training chains run.
    best_chain_ : int
        Index of the chain kept.
    chain_log_joint_ : ndarray of shape (n_chains_,)
        Final log joint of each chain.
    chain_score_ : ndarray of shape (n_chains_,)
        The selection score of each chain: mean log joint over its last
        ``max(1, n_iter // 10)`` sweeps.
    chain_ari_ : float
        Mean pairwise adjusted Rand index between the chains' training
        argmax (1.0: every chain grouped the objects the same way; NaN with
        one chain).
    variables_ : dict
        Modality -> number of variables V (each its own categorical over
        d_m / V bins), or None (one categorical over the modality's bins).
    """

    def __init__(
        self,
        n_iter: int = 200,
        lam: float = 0.1,
        gamma: float = 1.0,
        alpha0=None,
        weights=None,
        resample=None,
        resample_hyper: bool = False,
        hyper_prior: tuple = (1.0, 1.0),
        random_state=None,
        progress: bool = False,
        balance="adaptive",
        n_chains: int = 1,
        n_jobs=None,
        split_merge: int = 20,
        variables="auto",
        temper=None,
    ):
        self.n_iter = n_iter
        self.lam = lam
        self.gamma = gamma
        self.alpha0 = alpha0
        self.weights = weights
        self.resample = resample
        self.resample_hyper = resample_hyper
        self.hyper_prior = hyper_prior
        self.random_state = random_state
        self.progress = progress
        self.balance = balance
        self.n_chains = n_chains
        self.n_jobs = n_jobs
        self.split_merge = split_merge
        self.variables = variables
        self.temper = temper

    @property
    def log_likelihood_(self):
        """Deprecated name of :attr:`log_joint_` (it always held the log joint)."""
        warnings.warn("MHDP.log_likelihood_ is deprecated: it is the log joint, use log_joint_",
                      DeprecationWarning, stacklevel=2)
        try:
            return self.log_joint_
        except AttributeError:
            raise AttributeError("log_likelihood_") from None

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
        out["hyper_prior"] = [plain(x) for x in p["hyper_prior"]]
        out["random_state"] = int(p["random_state"]) if is_int(p["random_state"]) else None
        out["resample_hyper"] = bool(p["resample_hyper"])
        out["progress"] = bool(p["progress"])
        return out

    # --------------------------------------------------------------------- fit
    def _check_params(self, dataset) -> _FitConfig:
        if not isinstance(dataset, Dataset):
            raise InputError(f"fit expects an mhdp.data.Dataset, got {type(dataset).__name__}")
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
            weights=_per_modality("weights", self.weights, mods, settings, "weight"),
            alpha0=_per_modality("alpha0", None if self.alpha0 == "ml" else self.alpha0, mods, settings, "alpha0"),
            resample=_per_modality("resample", self.resample, mods, settings, "resample"),
            alpha0_ml=isinstance(self.alpha0, str) and self.alpha0 == "ml",
            n_chains=check_int("n_chains", self.n_chains, minimum=1),
            n_jobs=_check_n_jobs(self.n_jobs, self.n_chains),
            split_merge=check_int("split_merge", self.split_merge, minimum=0, maximum=10**6),
            variables=_resolve_variables(self.variables, dataset,
                                         _per_modality("resample", self.resample, mods, settings, "resample")),
            temper=_check_temper(self.temper, dataset),
        )

    def _fit_rng(self):
        """(seed, generator) of a fit: an int ``random_state`` is the seed; else one is drawn from it."""
        rs = self.random_state
        if is_int(rs):
            return int(rs), check_random_state(rs)
        seed = spawn_seed(check_random_state(rs))
        return seed, np.random.default_rng(seed)

    def fit(self, dataset: Dataset) -> "MHDP":
        """Run the collapsed Gibbs sampler on a dataset.

        Parameters
        ----------
        dataset : Dataset
            Training objects (see :func:`mhdp.data.load_dataset`).

        Returns
        -------
        self
        """
        cfg = self._check_params(dataset)
        seed, rng = self._fit_rng()
        mods = dataset.modalities
        counts = {m: dataset.counts[m] for m in mods}
        if any(v is not None for v in cfg.resample.values()):
            counts = {m: (resample_counts(counts[m], cfg.resample[m], rng) if cfg.resample[m] is not None else counts[m])
                      for m in mods}
        balance, features, pilot, rule = self._balance_plan(counts, cfg, rng)
        counts = {m: round_to_total(counts[m], balance[m], up=False) if balance[m] is not None else counts[m] for m in mods}
        tot = sum(counts[m].sum(axis=1) for m in mods)
        if np.any(tot == 0):
            j = int(np.flatnonzero(tot == 0)[0])
            raise InputError(f"object {dataset.object_ids[j]!r} has no features after resampling")
        n_tok = int(tot.sum())
        n_chains = cfg.n_chains
        n_jobs = min(cfg.n_jobs, n_chains)
        _check_fit_memory(n_tok, n_jobs)
        wvec = np.array([cfg.weights[m] for m in mods], dtype=np.float64)
        if cfg.alpha0_ml:
            cfg = dataclasses.replace(cfg, alpha0=self._pilot_alpha0(counts, mods, cfg, rng))
        avec = np.array([cfg.alpha0[m] for m in mods], dtype=np.float64)
        mats, wvec, avec = _state_inputs([counts[m] for m in mods], mods, wvec, avec, cfg.variables)
        # the "worth-median" pilot ran on these very counts from a copy of this stream, and scaled nothing: its
        # sweeps are this fit's first sweeps, bit for bit, so the fit goes on from them
        if (pilot is not None and n_chains == 1 and not cfg.alpha0_ml and pilot.n_iter <= cfg.n_iter
                and all(balance[m] is None for m in mods)):
            st, rng = pilot.state, pilot.rng
            lam, gamma, traces = self._run_sweeps(st, rng, cfg, start=pilot)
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
        self.resample_ = dict(cfg.resample)
        self.balance_ = balance
        self.balance_rule_ = rule
        self.features_ = features
        self.variables_ = {m: cfg.variables.get(m) for m in mods}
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
        if cfg.temper == "labels":
            from .labels import fit_temperature

            temper = fit_temperature(self)
        else:
            temper = cfg.temper
        if any(t != 1.0 for t in temper.values()):
            self.temper_ = temper
            self._finish()
        return self

    def _balance_plan(self, counts, cfg, rng):
        """(balance_, features_, pilot, balance_rule_): the total each modality is rounded to (None: left alone),
        N^m for the IG, the ``"worth-median"`` pilot run on the unscaled counts (a :class:`_PilotRun`, else None),
        and the named rule applied (``"adaptive"`` resolved; None for an int, a dict or None).

        ``balance`` applies to modalities without ``resample``: ``"auto"`` is
        :func:`mhdp._balance.balance_targets` (when the modalities' sizes
        differ tenfold or more, those above the median size are scaled down to
        it), ``"dispersion"`` / ``"worth"`` / ``"worth-median"`` refine it by a pilot fit
        (:func:`mhdp._balance.dispersion_targets`), ``"adaptive"`` is
        ``"dispersion"`` when that rule scales something and ``"worth-median"``
        otherwise, an int a cap for every
        modality, a dict per modality, None nothing. Histograms are only ever scaled *down* (largest-remainder
        rounding, deterministic), in training and for new objects alike; the
        IG's virtual observations have the median features a training object
        had, capped by the total.
        """
        mods = list(counts)
        b = self.balance
        pilot = rule = None
        sized = {m: counts[m] for m in mods if cfg.resample[m] is None}
        # modalities of several variables count towards the median size but are never scaled (one feature each)
        free = {m: c for m, c in sized.items() if not cfg.variables.get(m)}
        if b is None:
            target = {}
        elif isinstance(b, str):
            if b not in BALANCE_RULES:
                raise InputError(f"balance must be one of {', '.join(map(repr, BALANCE_RULES))}, None, a positive "
                                 f"integer or a per-modality dict, got {b!r}")
            target = {m: t for m, t in balance_targets(sized).items() if m in free}
            if b == "adaptive":  # lopsided sizes: "dispersion"; comparable ones: "worth-median"
                b = "dispersion" if target else "worth-median"
            rule = b
            if (b == "dispersion" and target) or (b in ("worth", "worth-median") and free):
                # "worth-median" runs its pilot on a copy of the stream: a fit that scales nothing is then bit for
                # bit the fit with balance=None (the pilot runs on every data set, not only on lopsided ones)
                keep = b == "worth-median" and not target  # a pilot on the fit's own counts: kept for the fit
                pilot_rng = copy.deepcopy(rng) if b == "worth-median" else rng
                assign, run = self._pilot_assign(counts, target, cfg, pilot_rng)
                pilot = run if keep else None
                target = dispersion_targets(free, assign, target, every=b != "dispersion",
                                            median_floor=b == "worth-median")
        elif isinstance(b, Mapping):
            unknown = set(b) - set(mods)
            if unknown:
                raise InputError(f"balance names unknown modalities {sorted(map(str, unknown))}; the data has {mods}")
            target = {m: check_int(f"balance[{m!r}]", v, minimum=1, maximum=10**7) for m, v in b.items() if v is not None}
            fixed = sorted(m for m in target if cfg.variables.get(m))
            if fixed:
                raise InputError(f"balance names modality {fixed[0]!r}, which has {cfg.variables[fixed[0]]} variables "
                                 "(one feature each) and cannot be scaled")
        else:
            n = check_int("balance", b, minimum=1, maximum=10**7)
            target = {m: n for m in free}
        balance = {m: (int(target[m]) if m in target and m in free else None) for m in mods}
        features = {}
        for m in mods:
            t = counts[m].sum(axis=1)
            t = t[t > 0]
            med = int(np.median(t)) if t.size else 0
            features[m] = min(med, balance[m]) if balance[m] is not None else None
        return balance, features, pilot, rule

    def _pilot_run(self, mats, mods, alpha0, cfg, rng) -> "_PilotRun":
        """A pilot fit (a quarter of the sweeps, at least 20) of the (J, d_m) count matrices ``mats`` of modalities
        ``mods``, Dirichlet parameters ``alpha0``, the fit's other settings."""
        pilot = dataclasses.replace(cfg, n_iter=max(20, cfg.n_iter // 4))
        _check_fit_memory(int(sum(int(np.asarray(x).sum()) for x in mats)), 1, what="the balancing's pilot fit")
        wvec = np.array([cfg.weights[m] for m in mods], dtype=np.float64)
        st = TrainState.from_counts(*_state_inputs(mats, mods, wvec, np.asarray(alpha0, dtype=np.float64),
                                                   cfg.variables), rng)
        lam, gamma, traces = self._run_sweeps(st, rng, pilot)
        return _PilotRun(st, rng, pilot.n_iter, lam, gamma, traces)

    def _pilot_categories(self, mats, mods, alpha0, cfg, rng) -> np.ndarray:
        """The training argmax of a pilot fit (:meth:`_pilot_run`)."""
        return self._pilot_run(mats, mods, alpha0, cfg, rng).argmax()

    def _pilot_assign(self, counts, target, cfg, rng):
        """``balance="dispersion"`` / ``"worth"`` / ``"worth-median"``: the pilot categories of the counts scaled
        down to ``target``, and the pilot run."""
        mods = list(counts)
        mats = [round_to_total(counts[m], target[m], up=False) if m in target else counts[m] for m in mods]
        run = self._pilot_run(mats, mods, [cfg.alpha0[m] for m in mods], cfg, rng)
        return run.argmax(), run

    def _pilot_alpha0(self, counts, mods, cfg, rng) -> dict:
        """``alpha0="ml"``: a pilot fit with alpha0 2, then each modality's alpha0 by the marginal likelihood of
        the pilot categories' pooled histograms (:func:`mhdp._balance.alpha0_ml`)."""
        assign = self._pilot_categories([counts[m] for m in mods], mods, np.full(len(mods), 2.0), cfg, rng)
        return alpha0_ml(counts, assign, variables=cfg.variables)

    def _run_chains(self, seed, mats, wvec, avec, cfg, n_jobs):
        """``n_chains`` independent chains, ``n_jobs`` at a time in threads; one result per chain, in order.

        Chain ``c`` draws everything (token order, sweeps) from
        ``default_rng(SeedSequence([seed, c]))``, so its result does not depend
        on ``n_jobs`` or on the order in which the chains finish.
        """
        import threading
        from concurrent.futures import ThreadPoolExecutor

        bar = None
        if self.progress:
            from tqdm.auto import tqdm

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
        if self.progress and tick is None:
            from tqdm.auto import tqdm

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
        variables = getattr(self, "variables_", None) or {}
        temper = getattr(self, "temper_", None) or {}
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
            raise InputError("this MHDP is not fitted yet: call fit(dataset) or MHDP.load(path)")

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
        obs = validate_observation(observation, self.dims_)
        if resample:
            obs = {m: (resample_counts(c, self.resample_[m], rng) if self.resample_.get(m) is not None and c.sum() > 0 else c)
                   for m, c in obs.items()}
        balance = getattr(self, "balance_", None) or {}
        # balanced modalities: scaled down to the total, never inflated (deterministic, so idempotent)
        return {m: (round_to_total(c, balance[m], up=False) if balance.get(m) is not None else c) for m, c in obs.items()}

    def _tokens(self, observation, rng, resample: bool, max_tokens=None):
        obs = self.prepare_observation(observation, rng, resample)
        if max_tokens is not None:
            n = sum(int(c.sum()) for c in obs.values())
            if n > max_tokens:
                raise InputError(
                    f"an observation of {n} features is too large to recognise here (at most {max_tokens} with "
                    f"these settings, {_gib(_memory_budget())} of memory allowed): resample it to fewer features "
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

        The training state is kept fixed (the paper fixes the training latent
        variables): the emissions and the table counts M_k of the categories
        stay as learned, and only the new object's tables and their dishes are
        sampled. A table may take a not-yet-seen category (weight gamma,
        uniform emission); its mass is the last entry.

        Parameters
        ----------
        observation : mapping
            Modality name -> (d_m,) counts; modalities left out are unobserved.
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
        n_samples = check_int("n_samples", n_samples, minimum=1)
        burn_in = check_int("burn_in", burn_in, minimum=0)
        thin = check_int("thin", thin, minimum=1)
        n_chains = check_int("n_chains", n_chains, minimum=1)
        if n_samples % n_chains:
            raise InputError(f"n_samples ({n_samples}) must be a multiple of n_chains ({n_chains})")
        rng = check_random_state(random_state)
        per = n_samples // n_chains
        C1 = self._theta.shape[0]
        observations = list(observations)
        room = _memory_budget() - 8 * C1 * n_samples * len(observations)
        if room < 0:
            raise InputError(
                f"{n_samples} samples of {C1} categories for {len(observations)} object(s) need "
                f"{_gib(8 * C1 * n_samples * len(observations))} of memory, more than the {_gib(_memory_budget())} "
                "allowed: lower n_samples (or recognise fewer objects at once)")
        toks, used, seeds = [], [], []
        for obs in observations:
            t, u = self._tokens(obs, rng, resample, max_tokens=room // (_REC_BYTES_PER_TOKEN * n_chains))
            room -= t.shape[0] * _REC_BYTES_PER_TOKEN * n_chains
            toks.extend([t] * n_chains)
            used.append(u)
            seeds.extend(int(s) for s in rng.integers(0, _U32, size=n_chains))
        lens = np.array([t.shape[0] for t in toks], dtype=np.int64)
        obj_start = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        tok = np.concatenate(toks) if toks else np.zeros(0, np.int64)
        out = np.zeros((len(toks), per, C1))
        _recognize.recognize_many(
            np.array(seeds, dtype=np.int64), obj_start, tok, self._bin_mod, self._wvec, self._theta,
            self._log_theta, self._prior, float(self.lam_), burn_in, per, thin, out,
        )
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
        v = (getattr(self, "variables_", None) or {}).get(modality)
        per = max(1, int(round(n / v))) if v else n
        return [(e, per) for e in variable_blocks(self.emissions_[modality], v)]

    def n_features(self, modality: str) -> int:
        """N^m: features a modality yields (its resample count, else the training median)."""
        self._check_fitted()
        if self.resample_.get(modality) is not None:
            return int(self.resample_[modality])
        if (getattr(self, "features_", None) or {}).get(modality) is not None:
            return int(self.features_[modality])
        tot = self.training_counts_[modality].sum(axis=1)
        tot = tot[tot > 0]
        return int(np.median(tot)) if tot.size else 0

    # ----------------------------------------------------------- model files
    def save(self, path) -> Path:
        """Write the model to ``path`` (``.npz`` + JSON metadata), atomically.

        The file holds only numeric arrays and a JSON string: it is read with
        ``allow_pickle=False``. It records the seed of the fit (``seed``).
        A model whose state is not finite or not consistent is refused
        (:class:`mhdp.errors.InputError`), so a saved file always loads.
        """
        self._check_fitted()
        path = Path(path)
        variables = getattr(self, "variables_", None) or {}
        temper = getattr(self, "temper_", None) or {}
        tempered = any(float(t) != 1.0 for t in temper.values())
        meta = {
            "format": "mhdp-model",
            # format 5 only for the balance rules added with it (their name is in the params), 4 with temperatures, 3 with
            # variables: other files stay readable by older readers
            "format_version": (FORMAT_VERSION if self.balance in ("adaptive", "worth-median") else 4 if tempered
                               else 3 if any(variables.values()) else 2),
            "mhdp_version": __version__,
            "params": self._json_params(),
            "seed": getattr(self, "seed_", None),
            "modalities": list(self.modalities_),
            "dims": self.dims_,
            "weights": self.weights_,
            "alpha0": self.alpha0_,
            "resample": self.resample_,
            "balance": getattr(self, "balance_", None),
            "features": getattr(self, "features_", None),
            "lam": self.lam_,
            "gamma": self.gamma_,
            "n_tables": self.n_tables_,
            "object_ids": self.object_ids_,
            "actions": self.actions_,
        }
        if self.balance in ("adaptive", "worth-median"):  # format 5; older rules are read back from the params
            meta["balance_rule"] = getattr(self, "balance_rule_", None)
        if any(variables.values()):
            meta["variables"] = {m: variables.get(m) for m in self.modalities_}
        if tempered:
            meta["temper"] = {m: float(temper.get(m, 1.0)) for m in self.modalities_}
        if getattr(self, "n_chains_", 1) > 1:
            meta["chains"] = {
                "n_chains": int(self.n_chains_),
                "best": int(self.best_chain_),
                "ari": float(self.chain_ari_),
                "log_joint": [float(x) for x in self.chain_log_joint_],
                "score": [float(x) for x in self.chain_score_],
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
            arrays[f"training_counts/{m}"] = self.training_counts_[m]
        if getattr(self, "training_labels_", None) is not None:
            arrays[_LABELS] = np.asarray(self.training_labels_, dtype=np.int64)

        def refuse(msg):
            raise InputError(f"cannot save {path}: {msg}")

        try:
            checked = _check_model_meta(json.loads(json.dumps(meta)), refuse)
            arrays = {k: np.asarray(v) for k, v in arrays.items()}
            _check_model_shapes(checked, {k: (a.shape, a.dtype) for k, a in arrays.items()}, refuse)
            _check_model_values(checked, arrays, refuse)
            text = json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as exc:
            refuse(f"the model's settings are not JSON numbers and strings ({exc})")
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"cannot write {path}: no such directory {parent}")
        buf = _stdio.BytesIO()
        np.savez_compressed(buf, meta=np.array(text), **arrays)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path) -> "MHDP":
        """Read a model written by :meth:`save`.

        A model file is input from someone else: only the known members of
        the ``.npz`` are read (no pickles, sizes checked before anything is
        decompressed), and every array's shape, dtype and values are checked
        against the metadata and each other before anything reaches a
        compiled kernel. Any problem raises :class:`mhdp.errors.ModelFileError`.
        """
        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"{path}: no such model file")

        def refuse(msg):
            raise ModelFileError(f"{path}: invalid mhdp model file: {msg}")

        def check_shapes(meta, shapes):
            meta = _check_model_meta(meta, refuse)
            _check_model_shapes(meta, shapes, refuse)
            return meta

        meta, arrays = _read_model_file(path, check_shapes)
        _check_model_values(meta, arrays, refuse)
        model = cls(**meta["params"])
        model.modalities_ = tuple(meta["modalities"])
        model.dims_ = dict(meta["dims"])
        model.weights_ = dict(meta["weights"])
        model.alpha0_ = dict(meta["alpha0"])
        model.resample_ = dict(meta["resample"])
        model.balance_ = meta.get("balance") or {m: None for m in model.modalities_}
        # files before "adaptive" hold no balance_rule: the rule was the named one of the params, if any
        rule = meta.get("balance_rule")
        pb = model.balance
        model.balance_rule_ = rule if rule is not None else (pb if isinstance(pb, str) and pb != "adaptive" else None)
        model.features_ = meta.get("features") or {m: None for m in model.modalities_}
        model.variables_ = meta.get("variables") or {m: None for m in model.modalities_}
        model.temper_ = meta.get("temper") or {m: 1.0 for m in model.modalities_}
        model.lam_ = meta["lam"]
        model.gamma_ = meta["gamma"]
        model.n_tables_ = meta["n_tables"]
        model.object_ids_ = list(meta["object_ids"])
        model.actions_ = meta["actions"]
        if meta["seed"] is not None:
            model.seed_ = meta["seed"]
        model.category_counts_ = arrays["category_counts"]
        model.category_tables_ = arrays["category_tables"]
        model.category_posterior_ = arrays["category_posterior"]
        model.log_joint_ = arrays["log_joint"]
        model.lam_trace_ = arrays["lam_trace"]
        model.gamma_trace_ = arrays["gamma_trace"]
        model.training_counts_ = {m: arrays[f"training_counts/{m}"] for m in model.modalities_}
        model.training_labels_ = arrays.get(_LABELS)
        ch = meta.get("chains")
        if ch is None:  # one chain (or a file from before several chains)
            model.n_chains_, model.best_chain_, model.chain_ari_ = 1, 0, float("nan")
            model.chain_log_joint_ = model.log_joint_[-1:].copy()
            tail = max(1, model.log_joint_.shape[0] // 10)
            model.chain_score_ = np.array([float(np.mean(model.log_joint_[-tail:]))])
        else:
            model.n_chains_, model.best_chain_, model.chain_ari_ = ch["n_chains"], ch["best"], ch["ari"]
            model.chain_log_joint_ = np.array(ch["log_joint"], dtype=np.float64)
            model.chain_score_ = np.array(ch["score"], dtype=np.float64)
        model._finish()
        return model


# ---------------------------------------------------------------------------
# Reading and checking model files
# ---------------------------------------------------------------------------

#: Largest member of a model file read (uncompressed), whatever the metadata says.
MAX_MEMBER_BYTES = 2**30
_MAX_META_BYTES = 2**28
_META_KEYS = {"format", "format_version", "mhdp_version", "params", "seed", "modalities", "dims", "weights",
              "alpha0", "resample", "lam", "gamma", "n_tables", "object_ids", "actions", "balance", "features",
              "chains", "variables", "temper", "balance_rule"}
_META_OPTIONAL = {"mhdp_version", "seed", "actions", "balance", "features", "chains", "variables", "temper",
                  "balance_rule"}
_ARRAY_KINDS = {  # member -> accepted dtype kinds, dtype it is converted to
    "category_counts": ("iuf", np.float64),
    "category_tables": ("iu", np.int64),
    "category_posterior": ("f", np.float64),
    "log_joint": ("f", np.float64),
    "lam_trace": ("f", np.float64),
    "gamma_trace": ("f", np.float64),
}
_TRAINING = "training_counts/"
_LABELS = "training_labels"  # optional: the training objects' labels (-1 = none)


def _npy_header(f):
    """(shape, fortran_order, dtype) of an .npy stream, refusing object dtypes."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise ValueError(f"dtype {dtype} is not a plain number or string")
    return shape, fortran, dtype


def _read_model_file(path, check_shapes):
    """The metadata and the known arrays of a model file, read defensively.

    Every member must be a known ``.npy``; its declared uncompressed size must
    be at most :data:`MAX_MEMBER_BYTES` and equal its header plus its data.
    ``check_shapes(meta, shapes)`` gets the parsed metadata and
    ``{member: (shape, dtype)}`` of the arrays before any array is
    decompressed (only the headers are), and returns the checked metadata.
    """
    import zipfile

    def bad(msg):
        raise ModelFileError(f"{path}: not an mhdp model file ({msg})")

    try:
        zf = zipfile.ZipFile(path)
    except Exception as exc:  # zipfile.BadZipFile, OSError, ValueError, ... from a damaged archive
        bad(f"not a readable .npz archive: {exc}")
    with zf:
        infos = zf.infolist()
        if len({i.filename for i in infos}) != len(infos):
            bad("an archive member appears twice")
        members = {}
        for info in infos:
            key = info.filename[:-4] if info.filename.endswith(".npy") else None
            if key is None or not (key == "meta" or key in _ARRAY_KINDS or key == "log_likelihood" or key == _LABELS
                                   or (key.startswith(_TRAINING) and len(key) > len(_TRAINING))):
                bad(f"unknown member {info.filename!r}")
            cap = _MAX_META_BYTES if key == "meta" else MAX_MEMBER_BYTES
            if info.file_size > cap:
                bad(f"member {key!r} declares {info.file_size} bytes, more than the {cap} allowed")
            members[key] = info
        if "meta" not in members:
            bad("no metadata")
        try:
            headers = {key: _member_header(zf, info, key, bad) for key, info in members.items()}
            meta = _parse_meta(_member_data(zf, members["meta"], headers["meta"], "meta", bad), bad)
            meta = check_shapes(meta, {k: (h[0], h[2]) for k, h in headers.items() if k != "meta"})
            arrays = {k: _member_data(zf, members[k], h, k, bad) for k, h in headers.items() if k != "meta"}
        except ModelFileError:
            raise
        except Exception as exc:  # anything a damaged archive raises: zipfile, zlib, numpy's header parser
            bad(f"{type(exc).__name__}: {exc}")
    return meta, arrays


def _member_header(zf, info, key, bad):
    """(shape, fortran_order, dtype, header length) of a member, its size checked against its header."""
    with zf.open(info) as f:
        shape, fortran, dtype = _npy_header(f)
        nbytes = (int(np.prod(shape, dtype=np.float64)) if shape else 1) * dtype.itemsize
        if f.tell() + nbytes != info.file_size:
            bad(f"member {key!r}: its header describes {nbytes} bytes of data, the archive {info.file_size - f.tell()}")
        return shape, fortran, dtype, f.tell()


def _member_data(zf, info, header, key, bad):
    shape, fortran, dtype, offset = header
    with zf.open(info) as f:
        f.read(offset)
        data = f.read(info.file_size - offset)
    if len(data) != info.file_size - offset:
        bad(f"member {key!r} is truncated")
    return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")


def _parse_meta(arr, bad):
    if arr.dtype.kind != "U" or arr.shape != ():
        bad("the metadata is not a JSON string")

    def no_constants(name):
        raise ValueError(f"{name} is not a number in JSON")

    try:
        meta = json.loads(str(arr[()]), parse_constant=no_constants)
    except ValueError as exc:
        bad(f"the metadata is not valid JSON: {exc}")
    if not isinstance(meta, dict) or meta.get("format") != "mhdp-model":
        bad("the metadata does not say format 'mhdp-model'")
    return meta


def _check_model_meta(meta, fail):
    """The metadata of a model file, checked (``fail(message)`` raises) and cleaned."""
    ver = meta.get("format_version")
    if not is_int(ver) or not 1 <= ver <= FORMAT_VERSION:
        fail(f"format version {ver!r} is not supported (this mhdp reads 1..{FORMAT_VERSION})")
    unknown = set(meta) - _META_KEYS
    if unknown:
        fail(f"unknown metadata keys {sorted(unknown)}")
    missing = _META_KEYS - _META_OPTIONAL - set(meta)
    if missing:
        fail(f"metadata keys {sorted(missing)} are missing")
    out = dict(meta)
    mods = meta["modalities"]
    if (not isinstance(mods, list) or not mods or not all(isinstance(m, str) and m for m in mods)
            or len(set(mods)) != len(mods)):
        fail("'modalities' must be a non-empty list of distinct names")
    out["modalities"] = mods = tuple(mods)
    try:
        out.update(_check_meta_values(meta, mods))
    except InputError as exc:
        fail(str(exc))
    return out


def _check_model_shapes(meta, shapes, fail):
    """The arrays' names, dtypes and shapes against the (checked) metadata and each other.

    ``shapes``: member -> (shape, dtype); a format-1 ``log_likelihood`` is renamed ``log_joint`` in place.
    """
    if meta["format_version"] < 2 and "log_likelihood" in shapes and "log_joint" not in shapes:
        shapes["log_joint"] = shapes.pop("log_likelihood")
    mods, dims = meta["modalities"], meta["dims"]
    expected = set(_ARRAY_KINDS) | {_TRAINING + m for m in mods} | ({_LABELS} & set(shapes))
    if set(shapes) != expected:
        extra, lack = sorted(set(shapes) - expected), sorted(expected - set(shapes))
        fail(" ".join(([f"arrays {lack} are missing."] if lack else []) + ([f"unexpected arrays {extra}."] if extra else [])))
    for key, (shape, dtype) in shapes.items():
        if dtype.kind not in _ARRAY_KINDS.get(key, ("iu",))[0] or dtype.itemsize > 8:
            fail(f"array {key!r} has dtype {dtype}")
    D = sum(dims[m] for m in mods)
    J = len(meta["object_ids"])
    tables = shapes["category_tables"][0]
    if len(tables) != 1 or tables[0] < 1:
        fail(f"category_tables has shape {tables}, expected (C,) with at least one category")
    C = tables[0]
    want = {"category_counts": ((C, D), "categories x bins of all modalities"),
            "category_posterior": ((J, C), "objects x categories")}
    want.update({_TRAINING + m: ((J, dims[m]), "objects x bins") for m in mods})
    if _LABELS in shapes:
        want[_LABELS] = ((J,), "one label per training object")
    for key, (shape, what) in want.items():
        if tuple(shapes[key][0]) != shape:
            fail(f"{key} has shape {tuple(shapes[key][0])}, expected {shape} ({what})")
    n = tuple(shapes["log_joint"][0])
    if len(n) != 1 or n[0] < 1:
        fail(f"the log-joint trace has shape {n}, expected (n_iter,) with n_iter >= 1")
    for key in ("lam_trace", "gamma_trace"):
        if tuple(shapes[key][0]) != n:
            fail(f"{key} has shape {tuple(shapes[key][0])}, expected {n} like the log-joint trace")


def _check_model_values(meta, arrays, fail):
    """The arrays' values (shapes already checked); converts ``arrays`` in place to float64 / int64."""
    if meta["format_version"] < 2 and "log_likelihood" in arrays and "log_joint" not in arrays:
        arrays["log_joint"] = arrays.pop("log_likelihood")
    for key, a in arrays.items():
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            fail(f"array {key!r} holds NaN or infinite values")
        low = -1 if key == _LABELS else 0
        if a.dtype.kind in "iu" and a.size and (a.min() < low or a.max() > 2**62):
            fail(f"array {key!r} holds negative or too large {'labels' if key == _LABELS else 'counts'}")
        arrays[key] = np.array(a, dtype=_ARRAY_KINDS.get(key, ("iu", np.int64))[1], order="C")
    tables = arrays["category_tables"]
    if tables.min() < 1:
        fail("every category must have at least one table (category_tables >= 1)")
    if int(tables.sum()) != meta["n_tables"]:
        fail(f"category_tables sum to {int(tables.sum())}, the metadata says {meta['n_tables']} tables")
    counts = arrays["category_counts"]
    if counts.min() < -1e-9 * max(1.0, float(np.abs(counts).max())):
        fail("category_counts holds negative counts")
    post = arrays["category_posterior"]
    if post.min() < -1e-9 or not np.allclose(post.sum(axis=1), 1.0, rtol=0, atol=1e-6):
        fail("category_posterior rows must be probabilities summing to 1")
    for key in ("lam_trace", "gamma_trace"):
        if arrays[key].min() <= 0:
            fail(f"{key} holds non-positive values")


def _check_meta_values(meta, mods):
    """The metadata's values, checked (raises InputError); ``mods`` already checked."""
    out = {}
    dims = meta["dims"]
    if not isinstance(dims, dict) or set(dims) != set(mods):
        raise InputError(f"'dims' must give the bins of each modality {list(mods)}")
    out["dims"] = {m: check_int(f"dims[{m!r}]", dims[m], minimum=1, maximum=2**31 - 1) for m in mods}
    for key, setting in (("weights", "weight"), ("alpha0", "alpha0"), ("resample", "resample")):
        v = meta[key]
        if not isinstance(v, dict) or set(v) != set(mods):
            raise InputError(f"{key!r} must give a value for each modality {list(mods)}")
        if setting == "resample" and any(x is None for x in v.values()):
            v = {m: x for m, x in v.items() if x is not None}
        out[key] = _per_modality(key, v, mods, {}, setting)
    for key in ("balance", "features"):  # optional: modality -> int or null
        v = meta.get(key)
        if v is None:
            out[key] = None
            continue
        if not isinstance(v, dict) or set(v) != set(mods):
            raise InputError(f"{key!r} must give a value (or null) for each modality {list(mods)}")
        out[key] = {m: (None if x is None else check_int(f"{key}[{m!r}]", x, minimum=0 if key == "features" else 1,
                                                          maximum=10**7)) for m, x in v.items()}
    v = meta.get("balance_rule")  # optional (format 5): the named balance rule a fit applied, or null
    if not (v is None or (isinstance(v, str) and v in BALANCE_RULES and v != "adaptive")):
        raise InputError(f"'balance_rule' must be one of {', '.join(repr(r) for r in BALANCE_RULES if r != 'adaptive')} "
                         f"or null, got {v!r}")
    out["balance_rule"] = v
    v = meta.get("variables")  # optional (format 3): modality -> number of variables or null
    if v is not None:
        if not isinstance(v, dict) or set(v) != set(mods):
            raise InputError(f"'variables' must give a value (or null) for each modality {list(mods)}")
        out["variables"] = {}
        for m, x in v.items():
            x = None if x is None else check_int(f"variables[{m!r}]", x, minimum=2, maximum=out["dims"][m])
            if x is not None and out["dims"][m] % x:
                raise InputError(f"variables[{m!r}] = {x} does not divide the modality's {out['dims'][m]} bins")
            out["variables"][m] = x
    v = meta.get("temper")  # optional (format 4): modality -> likelihood temperature in (0, 1]
    if v is not None:
        if not isinstance(v, dict) or set(v) != set(mods):
            raise InputError(f"'temper' must give a temperature for each modality {list(mods)}")
        out["temper"] = {m: check_real(f"temper[{m!r}]", x, minimum=1e-6, maximum=1.0) for m, x in v.items()}
    out["lam"] = check_positive("lam", meta["lam"], maximum=MAX_PARAMETER)
    out["gamma"] = check_positive("gamma", meta["gamma"], maximum=MAX_PARAMETER)
    out["n_tables"] = check_int("n_tables", meta["n_tables"], minimum=1)
    ids = meta["object_ids"]
    if not isinstance(ids, list) or not ids or not all(isinstance(i, str) for i in ids):
        raise InputError("'object_ids' must be a non-empty list of strings")
    seed = meta.get("seed")
    out["seed"] = None if seed is None else check_int("seed", seed, minimum=0)
    actions = meta.get("actions")
    if actions is not None:
        if not isinstance(actions, dict) or not actions or not all(
                isinstance(v, list) and all(isinstance(x, str) for x in v) for v in actions.values()):
            raise InputError("'actions' must map action names to lists of modalities")
        actions = {a: list(v) for a, v in normalize_actions(actions, mods).items()}
    out["actions"] = actions
    if meta.get("chains") is not None:
        out["chains"] = _check_chains_meta(meta["chains"])
    out["params"] = _check_params_json(meta["params"], mods)
    if out["seed"] is None and is_int(out["params"]["random_state"]):
        out["seed"] = int(out["params"]["random_state"])  # format 1: the seed was the int random_state
    return out


def _check_chains_meta(ch):
    """The optional ``chains`` report of a model file (several training chains; raises InputError)."""
    keys = {"n_chains", "best", "ari", "log_joint", "score"}
    if not isinstance(ch, dict) or set(ch) != keys:
        raise InputError(f"'chains' must be an object with the keys {sorted(keys)}")
    n = check_int("chains n_chains", ch["n_chains"], minimum=2)
    best = check_int("chains best", ch["best"], minimum=0, maximum=n - 1)
    ari = check_real("chains ari", ch["ari"], minimum=-1.0, maximum=1.0)
    out = {"n_chains": n, "best": best, "ari": ari}
    for key in ("log_joint", "score"):
        v = ch[key]
        if not isinstance(v, list) or len(v) != n:
            raise InputError(f"chains {key} must be a list of {n} numbers")
        out[key] = [check_real(f"chains {key}", x) for x in v]
    if max(out["score"]) != out["score"][best]:
        raise InputError("chains best is not the chain with the highest score")
    return out


#: Constructor parameters added after format 1, with the value that files lacking them were fitted with.
_PARAMS_BEFORE = {"split_merge": 0, "variables": None, "temper": None}


def _check_params_json(params, mods):
    """The constructor parameters stored in a model file (raises InputError)."""
    if not isinstance(params, dict):
        raise InputError("'params' must be a JSON object")
    known = MHDP().get_params(deep=False)
    unknown = set(params) - set(known)
    if unknown:
        raise InputError(f"unknown parameters {sorted(unknown)}")
    # files written before a parameter existed were fitted without it: their defaults of that time
    p = {**known, **_PARAMS_BEFORE, **params}
    check_int("params n_iter", p["n_iter"], minimum=1)
    check_positive("params lam", p["lam"], maximum=MAX_PARAMETER)
    check_positive("params gamma", p["gamma"], maximum=MAX_PARAMETER)
    b = p["balance"]
    if not (b is None or b in BALANCE_RULES or (is_int(b) and 1 <= b <= 10**7) or isinstance(b, dict)):
        raise InputError(f"params balance must be one of {', '.join(map(repr, BALANCE_RULES))}, null, an integer or "
                         f"a per-modality object, got {b!r}")
    check_int("params split_merge", p["split_merge"], minimum=0, maximum=10**6)
    v = p["variables"]
    if not (v is None or v == "auto" or (is_int(v) and v >= 1) or isinstance(v, dict)):
        raise InputError(f"params variables must be 'auto', null, a number of variables or a per-modality object, got {v!r}")
    t = p["temper"]
    if not (t is None or t == "labels" or (is_real(t) and not isinstance(t, bool) and 0 < t <= 1) or isinstance(t, dict)):
        raise InputError(f"params temper must be null, 'labels', a temperature in (0, 1] or a per-modality object, got {t!r}")
    for key, setting in (("alpha0", "alpha0"), ("weights", "weight"), ("resample", "resample")):
        v = p[key]
        if key == "alpha0" and v == "ml":
            continue
        if v is not None:
            if isinstance(v, (list, str, bool)):
                raise InputError(f"params {key} must be a number or a per-modality object, got {v!r}")
            if isinstance(v, dict) and setting == "resample":
                v = {m: x for m, x in v.items() if x is not None}
            _per_modality(f"params {key}", v, mods, {}, setting)
    for key in ("resample_hyper", "progress"):
        if not isinstance(p[key], bool):
            raise InputError(f"params {key} must be true or false, got {p[key]!r}")
    hp = p["hyper_prior"]
    if not isinstance(hp, (list, tuple)) or len(hp) != 2:
        raise InputError(f"params hyper_prior must be a pair, got {hp!r}")
    p["hyper_prior"] = tuple(check_positive("params hyper_prior", x, maximum=MAX_PARAMETER) for x in hp)
    if p["random_state"] is not None:
        check_int("params random_state", p["random_state"], minimum=0)
    check_int("params n_chains", p["n_chains"], minimum=1)
    if p["n_jobs"] is not None:
        _check_n_jobs(p["n_jobs"], p["n_chains"])
    return p


