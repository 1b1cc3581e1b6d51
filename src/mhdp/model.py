"""The Multimodal Hierarchical Dirichlet Process (MHDP) estimator.

A Chinese restaurant franchise whose restaurants are objects and whose
customers are the features of several modalities (Nakamura et al. 2011;
section 3 of Taniguchi, Takano & Yoshino). Each modality m has its own
Dirichlet(alpha0^m)-categorical emission per category and a weight w^m with
which its features count at a table. Learning is collapsed Gibbs sampling of
the table of every feature and the dish (category) of every table; the number
of categories is inferred.

The compiled workers live in :mod:`mhdp._gibbs`; this module holds the
estimator, its validation, recognition of new objects and model files.
"""

from __future__ import annotations

import dataclasses
import io as _stdio
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from . import _gibbs
from ._validation import check_random_state
from ._version import __version__
from .errors import InputError, ModelFileError
from .data import Dataset, resample_counts, validate_observation
from .util import atomic_write_bytes

__all__ = ["MHDP", "Recognition", "FORMAT_VERSION"]

#: Version of the model file format written by :meth:`MHDP.save`.
FORMAT_VERSION = 1
_U32 = 2**32 - 1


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


def _check_positive(name, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be a positive number, got {value!r}")
    return v


def _check_int(name, value, minimum=0):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class MHDP:
    """Multimodal Hierarchical Dirichlet Process with a collapsed Gibbs sampler.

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
    alpha0 : float or dict, default=2.0
        Symmetric Dirichlet prior of the emissions, one value or one per
        modality. Overrides the dataset's ``modalities.toml``.
    weights : dict, optional
        Modality weight w^m (default 1, or the dataset's ``modalities.toml``).
    resample : dict, optional
        Modality -> N^m: resample every histogram to N^m features before
        fitting and recognition, as the paper does (Experiment 1: v=100,
        as=80, ah=130, h=30). Default: the dataset's ``modalities.toml``,
        else no resampling.
    resample_hyper : bool, default=False
        Resample lambda and gamma after each sweep with the auxiliary-variable
        updates of Escobar & West (1995) and Teh et al. (2006), under
        Gamma(``hyper_prior``) priors.
    hyper_prior : tuple of float, default=(1.0, 1.0)
        Shape and rate of the Gamma priors on lambda and gamma.
    random_state : None, int or numpy.random.Generator
    progress : bool, default=False
        Show a progress bar while fitting.

    Attributes
    ----------
    modalities_ : tuple of str
    dims_ : dict
        Modality -> number of bins.
    n_categories_ : int
        Number of categories C in the final state.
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
    log_likelihood_ : ndarray of shape (n_iter,)
        Log joint probability of features, tables and dishes after each sweep
        (exact for unit weights).
    n_tables_ : int
    actions_ : dict or None
        Action name -> modalities, from the dataset's ``modalities.toml``
        (used by :class:`mhdp.active.ActivePerception` when none are given).
    """

    def __init__(
        self,
        n_iter: int = 200,
        lam: float = 0.1,
        gamma: float = 1.0,
        alpha0=2.0,
        weights: Mapping[str, float] | None = None,
        resample: Mapping[str, int] | None = None,
        resample_hyper: bool = False,
        hyper_prior: tuple = (1.0, 1.0),
        random_state=None,
        progress: bool = False,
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

    # ------------------------------------------------------------------ params
    def get_params(self) -> dict:
        """Constructor parameters (JSON-serialisable except ``random_state`` generators)."""
        return {
            "n_iter": self.n_iter,
            "lam": self.lam,
            "gamma": self.gamma,
            "alpha0": self.alpha0,
            "weights": None if self.weights is None else dict(self.weights),
            "resample": None if self.resample is None else dict(self.resample),
            "resample_hyper": self.resample_hyper,
            "hyper_prior": list(self.hyper_prior),
            "random_state": self.random_state if isinstance(self.random_state, (int, type(None))) else None,
            "progress": self.progress,
        }

    def _per_modality(self, name, value, mods, settings, key, default, positive=True, integer=False):
        out = {}
        for m in mods:
            v = default
            if m in settings and key in settings[m]:
                v = settings[m][key]
            if isinstance(value, Mapping):
                if m in value:
                    v = value[m]
            elif value is not None:
                v = value
            if v is not None:
                if integer:
                    v = _check_int(f"{name}[{m!r}]", v, minimum=1)
                else:
                    v = _check_positive(f"{name}[{m!r}]", v)
            out[m] = v
        if isinstance(value, Mapping):
            unknown = set(value) - set(mods)
            if unknown:
                raise InputError(f"{name} names unknown modalities {sorted(unknown)}; the data has {list(mods)}")
        return out

    # --------------------------------------------------------------------- fit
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
        if not isinstance(dataset, Dataset):
            raise InputError(f"fit expects an mhdp.data.Dataset, got {type(dataset).__name__}")
        n_iter = _check_int("n_iter", self.n_iter, minimum=1)
        lam = _check_positive("lam", self.lam)
        gamma = _check_positive("gamma", self.gamma)
        a_hyp, b_hyp = (_check_positive("hyper_prior[0]", self.hyper_prior[0]), _check_positive("hyper_prior[1]", self.hyper_prior[1]))
        mods = dataset.modalities
        settings = dataset.settings or {}
        weights = self._per_modality("weights", self.weights, mods, settings, "weight", 1.0)
        alpha0 = self._per_modality("alpha0", self.alpha0, mods, settings, "alpha0", 1.0)
        resample = self._per_modality("resample", self.resample, mods, settings, "resample", None, integer=True)
        rng = check_random_state(self.random_state)

        counts = {m: dataset.counts[m] for m in mods}
        if any(v is not None for v in resample.values()):
            counts = {m: (resample_counts(counts[m], resample[m], rng) if resample[m] is not None else counts[m]) for m in mods}
        dims = np.array([counts[m].shape[1] for m in mods], dtype=np.int64)
        bin_offset = np.concatenate([[0], np.cumsum(dims)]).astype(np.int64)
        bin_mod = np.repeat(np.arange(len(mods)), dims).astype(np.int64)
        wvec = np.array([weights[m] for m in mods], dtype=np.float64)
        avec = np.array([alpha0[m] for m in mods], dtype=np.float64)

        J, D = counts[mods[0]].shape[0], int(bin_offset[-1])
        tot = np.zeros(J, dtype=np.int64)
        n_w = np.zeros(J)  # weighted number of features per object
        for m, w in zip(mods, wvec):
            t_m = counts[m].sum(axis=1)
            tot += t_m
            n_w += w * t_m
        if np.any(tot == 0):
            j = int(np.flatnonzero(tot == 0)[0])
            raise InputError(f"object {dataset.object_ids[j]!r} has no features after resampling")
        obj_start = np.concatenate([[0], np.cumsum(tot)]).astype(np.int64)
        n_tok = int(obj_start[-1])
        _TrainState.check_size(n_tok)
        # the tokens (global bins), each object's in a random order, shuffled once (the sampler visits them in order)
        tok_bin = np.empty(n_tok, dtype=np.int32)
        fill = obj_start[:-1].copy()
        c64 = [np.ascontiguousarray(counts[m], dtype=np.int64) for m in mods]
        for j0 in range(0, J, 4096):  # blocks of objects, so their tokens stay in cache across modalities
            j1 = min(J, j0 + 4096)
            for mi in range(len(mods)):
                _gibbs.fill_tokens(int(rng.integers(0, _U32)), c64[mi][j0:j1], int(bin_offset[mi]),
                                   obj_start[j0 : j1 + 1], fill[j0:j1], tok_bin)
        del c64

        st = _TrainState(n_tok, J, obj_start, len(mods), D, dims, avec)
        trace = np.empty(n_iter)
        lam_trace = np.empty(n_iter)
        gamma_trace = np.empty(n_iter)

        it = range(n_iter)
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=n_iter, desc="Gibbs sweeps", unit="sweep", leave=False, disable=None)
        for i in it:
            start = 0
            while True:
                st.ensure_capacity()
                seed = int(rng.integers(0, _U32))
                stop = _gibbs.gibbs_sweep(
                    seed, start, obj_start, tok_bin, st.tok_table, bin_mod, wvec, avec, dims, lam, gamma,
                    st.table_n, st.table_ntok, st.table_dish, st.slot_perm, st.slot_pos, st.n_tables,
                    st.dish_bin, st.dish_mod, st.dish_inv, st.dish_tables, st.dish_ntok, st.dish_list,
                    st.dish_pos, st.n_dishes, st.dish_free, st.n_free, st.total_tables, True,
                )
                if stop < 0:
                    break
                st.grow()
                start = stop
            if self.resample_hyper:
                lam, gamma = _resample_concentrations(rng, lam, gamma, n_w, st.n_tables, int(st.n_dishes[0]), a_hyp, b_hyp)
            trace[i] = st.log_joint(n_w, bin_mod, wvec, avec, dims, lam, gamma, obj_start)
            lam_trace[i] = lam
            gamma_trace[i] = gamma
            if bar is not None:
                bar.update(1)
                bar.set_postfix(categories=int(st.n_dishes[0]), tables=int(st.total_tables[0]), refresh=False)
        if bar is not None:
            bar.close()

        # ---- final state: compact the categories ------------------------------
        active = np.sort(st.dish_list[: st.n_dishes[0]])
        slots = np.flatnonzero(st.table_ntok > 0)
        slot_obj = np.searchsorted(obj_start, slots, side="right") - 1
        post = np.zeros((J, st.dish_bin.shape[0]))
        np.add.at(post, (slot_obj, st.table_dish[slots]), st.table_n[slots])
        post = post[:, active] / n_w[:, None]
        # order categories by the first training object for which each is the argmax
        am = np.argmax(post, axis=1)
        first = np.full(active.shape[0], J + np.arange(active.shape[0]))
        for j in range(J - 1, -1, -1):
            first[am[j]] = j
        order = np.argsort(first, kind="stable")
        active = active[order]
        post = post[:, order]

        self.modalities_ = tuple(mods)
        self.dims_ = {m: int(d) for m, d in zip(mods, dims)}
        self.weights_ = dict(weights)
        self.alpha0_ = dict(alpha0)
        self.resample_ = dict(resample)
        self.lam_ = float(lam)
        self.gamma_ = float(gamma)
        self.category_counts_ = st.dish_bin[active].copy()  # weighted counts (C, D)
        self.category_tables_ = st.dish_tables[active].astype(np.int64)
        self.category_posterior_ = post
        self.log_likelihood_ = trace
        self.lam_trace_ = lam_trace
        self.gamma_trace_ = gamma_trace
        self.n_tables_ = int(st.total_tables[0])
        self.object_ids_ = list(dataset.object_ids)
        self.actions_ = None if dataset.actions is None else {a: list(v) for a, v in dataset.actions.items()}
        self.training_counts_ = {m: counts[m].copy() for m in mods}
        self._finish()
        return self

    def _finish(self):
        """Derive emission matrices from the stored category counts."""
        mods = self.modalities_
        dims = np.array([self.dims_[m] for m in mods])
        off = np.concatenate([[0], np.cumsum(dims)])
        C = self.category_counts_.shape[0]
        self.n_categories_ = int(C)
        self.training_argmax_ = np.argmax(self.category_posterior_, axis=1).astype(np.int64)
        em = {}
        for i, m in enumerate(mods):
            cnt = self.category_counts_[:, off[i] : off[i + 1]]
            a0 = self.alpha0_[m]
            e = np.empty((C + 1, dims[i]))
            e[:C] = (np.maximum(cnt, 0.0) + a0) / (np.maximum(cnt, 0.0).sum(axis=1, keepdims=True) + dims[i] * a0)
            e[C] = 1.0 / dims[i]
            em[m] = e
        self.emissions_ = em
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
        return obs

    def _tokens(self, observation, rng, resample: bool):
        obs = self.prepare_observation(observation, rng, resample)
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
        n_samples = _check_int("n_samples", n_samples, minimum=1)
        burn_in = _check_int("burn_in", burn_in, minimum=0)
        thin = _check_int("thin", thin, minimum=1)
        n_chains = _check_int("n_chains", n_chains, minimum=1)
        if n_samples % n_chains:
            raise InputError(f"n_samples ({n_samples}) must be a multiple of n_chains ({n_chains})")
        rng = check_random_state(random_state)
        per = n_samples // n_chains
        toks, used, seeds = [], [], []
        for obs in observations:
            t, u = self._tokens(obs, rng, resample)
            toks.extend([t] * n_chains)
            used.append(u)
            seeds.extend(int(s) for s in rng.integers(0, _U32, size=n_chains))
        lens = np.array([t.shape[0] for t in toks], dtype=np.int64)
        obj_start = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        tok = np.concatenate(toks) if toks else np.zeros(0, np.int64)
        C1 = self._theta.shape[0]
        out = np.zeros((len(toks), per, C1))
        _gibbs.recognize_many(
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

        The mean over posterior samples of ``pi @ emissions_[modality]``.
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
        defaults to the model's N^m.
        """
        self._check_fitted()
        rng = check_random_state(random_state)
        if modality not in self.emissions_:
            raise InputError(f"unknown modality {modality!r}; the model has {list(self.modalities_)}")
        if n_features is None:
            n_features = self.n_features(modality)
        rec = self.recognize(observation, n_samples, random_state=rng, **kwargs)
        pi = rec.samples[rng.integers(rec.samples.shape[0])]
        p = pi @ self.emissions_[modality]
        return rng.multinomial(int(n_features), p / p.sum())

    def n_features(self, modality: str) -> int:
        """N^m: features a modality yields (its resample count, else the training median)."""
        self._check_fitted()
        if self.resample_.get(modality) is not None:
            return int(self.resample_[modality])
        tot = self.training_counts_[modality].sum(axis=1)
        tot = tot[tot > 0]
        return int(np.median(tot)) if tot.size else 0

    # ----------------------------------------------------------- model files
    def save(self, path) -> Path:
        """Write the model to ``path`` (``.npz`` + JSON metadata), atomically.

        The file holds only numeric arrays and a JSON string: it is read with
        ``allow_pickle=False``.
        """
        self._check_fitted()
        path = Path(path)
        meta = {
            "format": "mhdp-model",
            "format_version": FORMAT_VERSION,
            "mhdp_version": _version(),
            "params": self.get_params(),
            "modalities": list(self.modalities_),
            "dims": self.dims_,
            "weights": self.weights_,
            "alpha0": self.alpha0_,
            "resample": self.resample_,
            "lam": self.lam_,
            "gamma": self.gamma_,
            "n_tables": self.n_tables_,
            "object_ids": self.object_ids_,
            "actions": self.actions_,
        }
        arrays = {
            "meta": np.array(json.dumps(meta)),
            "category_counts": self.category_counts_,
            "category_tables": self.category_tables_,
            "category_posterior": self.category_posterior_,
            "log_likelihood": self.log_likelihood_,
            "lam_trace": self.lam_trace_,
            "gamma_trace": self.gamma_trace_,
        }
        for m in self.modalities_:
            arrays[f"training_counts/{m}"] = self.training_counts_[m]
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"cannot write {path}: no such directory {parent}")
        buf = _stdio.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path) -> "MHDP":
        """Read a model written by :meth:`save` (``allow_pickle=False``)."""
        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"{path}: no such model file")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError, ...
            raise ModelFileError(f"{path}: not an mhdp model file ({type(exc).__name__}: {exc})") from None
        try:
            meta = json.loads(str(data["meta"]))
        except (KeyError, ValueError):
            raise ModelFileError(f"{path}: not an mhdp model file (no metadata)") from None
        if meta.get("format") != "mhdp-model":
            raise ModelFileError(f"{path}: not an mhdp model file")
        ver = meta.get("format_version")
        if not isinstance(ver, int) or ver > FORMAT_VERSION or ver < 1:
            raise ModelFileError(f"{path}: model format version {ver!r} is not supported (this mhdp reads 1..{FORMAT_VERSION})")
        params = dict(meta["params"])
        model = cls(**params)
        try:
            model.modalities_ = tuple(meta["modalities"])
            model.dims_ = {m: int(meta["dims"][m]) for m in model.modalities_}
            model.weights_ = {m: float(meta["weights"][m]) for m in model.modalities_}
            model.alpha0_ = {m: float(meta["alpha0"][m]) for m in model.modalities_}
            model.resample_ = {m: (None if meta["resample"][m] is None else int(meta["resample"][m])) for m in model.modalities_}
            model.lam_ = float(meta["lam"])
            model.gamma_ = float(meta["gamma"])
            model.n_tables_ = int(meta["n_tables"])
            model.object_ids_ = list(meta["object_ids"])
            model.actions_ = meta.get("actions")
            model.category_counts_ = np.asarray(data["category_counts"], dtype=np.float64)
            model.category_tables_ = np.asarray(data["category_tables"], dtype=np.int64)
            model.category_posterior_ = np.asarray(data["category_posterior"], dtype=np.float64)
            model.log_likelihood_ = data["log_likelihood"]
            model.lam_trace_ = data["lam_trace"]
            model.gamma_trace_ = data["gamma_trace"]
            model.training_counts_ = {m: data[f"training_counts/{m}"] for m in model.modalities_}
        except KeyError as exc:
            raise ModelFileError(f"{path}: model file is missing {exc}") from None
        D = sum(model.dims_.values())
        if model.category_counts_.ndim != 2 or model.category_counts_.shape[1] != D:
            raise ModelFileError(f"{path}: category counts have shape {model.category_counts_.shape}, expected (C, {D})")
        model._finish()
        return model

    def __repr__(self):
        p = self.get_params()
        inner = ", ".join(f"{k}={v!r}" for k, v in p.items() if k != "progress")
        return f"MHDP({inner})"


def _version():
    return __version__


def _resample_concentrations(rng, lam, gamma, n_w, n_tables, n_dishes, a, b, n_rounds=5):
    """Auxiliary-variable updates of lambda and gamma (Escobar & West 1995; Teh et al. 2006)."""
    T = float(n_tables.sum())
    K = float(n_dishes)
    for _ in range(n_rounds):
        # gamma: the top-level DP with T "customers" (tables) and K dishes
        eta = rng.beta(gamma + 1.0, T)
        rate = b - np.log(eta)
        odds = (a + K - 1.0) / (T * rate)
        shape = a + K if rng.random() < odds / (1.0 + odds) else a + K - 1.0
        gamma = rng.gamma(shape, 1.0 / rate)
        # lambda: J restaurant processes sharing one concentration
        w = rng.beta(lam + 1.0, n_w)
        s = rng.random(n_w.shape[0]) < (n_w / (n_w + lam))
        lam = rng.gamma(a + T - s.sum(), 1.0 / (b - np.log(w).sum()))
    return float(max(lam, 1e-6)), float(max(gamma, 1e-6))


class _TrainState:
    """The arrays of the training sampler's state (see :mod:`mhdp._gibbs`).

    Per feature: ``tok_table``, ``table_ntok``, ``table_dish`` (int32) and
    ``table_n`` (float64, the weighted table sizes) -- 20 bytes, plus the
    caller's int32 ``tok_bin``. ``slot_perm`` / ``slot_pos`` are empty (the
    kernel keeps each object's tables compact). The dish arrays are
    Fortran-ordered so the kernel's loops over dishes are contiguous.
    """

    _MAX_TOK = 2**31 - 1

    @classmethod
    def check_size(cls, n_tok):
        if n_tok > cls._MAX_TOK:
            raise InputError(f"{n_tok} features in total; the sampler supports at most {cls._MAX_TOK}")

    def __init__(self, n_tok, J, obj_start, n_mod, D, dims, alpha0, kcap=32):
        self.check_size(n_tok)
        # written here (np.full, not calloc'd lazy zero pages): page faults taken inside the
        # sampler's first sweep cost more than a sequential fill
        self.tok_table = np.full(n_tok, -1, dtype=np.int32)
        self.table_n = np.full(n_tok, 0.0)
        self.table_ntok = np.full(n_tok, 0, dtype=np.int32)
        self.table_dish = np.full(n_tok, 0, dtype=np.int32)
        self.slot_perm = np.zeros(0, dtype=np.int32)
        self.slot_pos = np.zeros(0, dtype=np.int32)
        self.n_tables = np.zeros(J, dtype=np.int64)
        self.total_tables = np.zeros(1, dtype=np.int64)
        self.n_mod, self.D = n_mod, D
        self.dims, self.alpha0 = dims, alpha0
        self.n_dishes = np.zeros(1, dtype=np.int64)
        self.n_free = np.zeros(1, dtype=np.int64)
        self._alloc(kcap)

    def _alloc(self, kcap, old=None):
        dish_bin = np.zeros((kcap, self.D), order="F")
        dish_mod = np.zeros((kcap, self.n_mod), order="F")
        dish_inv = np.asfortranarray(np.tile(1.0 / (self.dims * self.alpha0), (kcap, 1)))
        dish_tables = np.zeros(kcap, dtype=np.int64)
        dish_ntok = np.zeros(kcap, dtype=np.int64)
        dish_list = np.zeros(kcap, dtype=np.int64)
        dish_pos = np.full(kcap, -1, dtype=np.int64)
        if old is None:
            dish_free = np.arange(kcap - 1, -1, -1, dtype=np.int64)
            self.n_free[0] = kcap
        else:
            k0 = old.dish_bin.shape[0]
            dish_bin[:k0] = old.dish_bin
            dish_mod[:k0] = old.dish_mod
            dish_inv[:k0] = old.dish_inv
            dish_tables[:k0] = old.dish_tables
            dish_ntok[:k0] = old.dish_ntok
            dish_list[:k0] = old.dish_list
            dish_pos[:k0] = old.dish_pos
            nf = int(self.n_free[0])
            newfree = np.arange(kcap - 1, k0 - 1, -1, dtype=np.int64)
            dish_free = np.concatenate([newfree, old.dish_free[:nf]])
            dish_free = np.concatenate([dish_free, np.zeros(kcap - dish_free.shape[0], dtype=np.int64)])
            self.n_free[0] = nf + newfree.shape[0]
        self.dish_bin, self.dish_mod, self.dish_inv = dish_bin, dish_mod, dish_inv
        self.dish_tables, self.dish_ntok = dish_tables, dish_ntok
        self.dish_list, self.dish_pos, self.dish_free = dish_list, dish_pos, dish_free

    def grow(self):
        old = dataclasses.make_dataclass("Old", [])()
        for k in ("dish_bin", "dish_mod", "dish_inv", "dish_tables", "dish_ntok", "dish_list", "dish_pos", "dish_free"):
            setattr(old, k, getattr(self, k))
        self._alloc(2 * self.dish_bin.shape[0], old)

    def ensure_capacity(self):
        """Keep free dish rows for the table moves (which cannot grow the arrays)."""
        while self.n_free[0] < int(self.n_dishes[0]) + 8:
            self.grow()

    def log_joint(self, n_w, bin_mod, wvec, avec, dims, lam, gamma, obj_start):
        """Log joint of the features, the seating and the dishes; ``n_w`` = weighted features per object."""
        return _gibbs.log_joint(self.dish_bin, self.dish_list, self.n_dishes, self.dish_tables, bin_mod, wvec, avec,
                                dims, obj_start, self.n_tables, self.table_n, n_w, float(lam), float(gamma))
