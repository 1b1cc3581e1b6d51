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

* :func:`fit_ensemble` -- C models fitted with seeds derived from one (:func:`ensemble_seeds`);
* :func:`check_ensemble` -- the rules an ensemble follows (fitted, the same modalities, bins and actions).

The decisions over C models are :class:`mhdp.active.ActivePerception`'s (one path for C >= 1: an ensemble of
one is the single model bit for bit); :class:`mhdp.session.Session`, :func:`mhdp.session.plan`,
:func:`mhdp.protocol.evaluate`, the server and the Gymnasium environment take a perceiver, or a model or a
sequence of models from which they build one (:func:`mhdp.active.as_perceiver`).

Categories are not aligned across models (category 3 of one model need not
be category 3 of another), so no posterior is averaged: a session reports the
first model's posterior and category, and every model's in
:attr:`mhdp.session.Session.posteriors`.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ._validation import check_int, check_random_state, is_int, spawn_seed
from .errors import InputError
from .model import MHDP

__all__ = ["fit_ensemble", "ensemble_seeds", "check_ensemble", "as_models", "as_caches"]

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
