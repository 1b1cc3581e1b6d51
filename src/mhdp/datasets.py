"""Built-in data: the synthetic generator of the paper's Experiment 2."""

from __future__ import annotations

import numpy as np

from ._validation import check_random_state
from .errors import InputError
from .data import Dataset

__all__ = ["synthetic", "synthetic_alpha"]


def synthetic_alpha(n_modalities: int, first: float = 10.0, step: float = 0.4) -> np.ndarray:
    """Dirichlet concentration per modality used to draw the class distributions.

    The paper (section 6) sets alpha = 10 for modality 1 and 0.4 (m - 1) for
    m > 1: modality 1 is nearly uniform in every class (little information),
    modality 2 the most peaked, later ones gradually flatter.
    """
    a = np.array([first] + [step * (m - 1) for m in range(2, n_modalities + 1)], dtype=np.float64)
    return a


def synthetic(
    n_objects: int | None = None,
    *,
    n_pure: int = 14,
    n_mixed: int = 7,
    objects_per_class: int = 3,
    n_modalities: int = 20,
    n_bins: int = 10,
    n_features: int = 20,
    alpha_first: float = 10.0,
    alpha_step: float = 0.4,
    random_state=None,
) -> Dataset:
    """Generate the synthetic data of the paper's Experiment 2.

    Each of ``n_pure`` pure classes draws, for each modality m, a categorical
    distribution over ``n_bins`` bins from a symmetric Dirichlet whose
    concentration is :func:`synthetic_alpha`. Mixed class i (i = 1..n_mixed)
    averages the distributions of pure classes 2i-1 and 2i. Every object
    draws ``n_features`` features per modality from its class. The paper does
    not state the number of bins; 10 is used by default (documented in the
    README). Objects are ordered class by class, pure classes first, so with
    the defaults objects 43-63 (1-based) are the mixed ones, as in the paper
    (its object 51 is a mixed object).

    Parameters
    ----------
    n_objects : int, optional
        Total number of objects. Default: ``objects_per_class`` per class
        (63 with the paper's settings). When given, objects are spread over the
        classes as evenly as possible (for scaling benchmarks).
    n_pure, n_mixed, objects_per_class, n_modalities, n_bins, n_features
        The recipe's sizes (paper: 14, 7, 3, 20, unstated, 20).
    alpha_first, alpha_step : float
        Concentrations: ``alpha_first`` for modality 1, ``alpha_step (m-1)``
        for m > 1.
    random_state : None, int or numpy.random.Generator

    Returns
    -------
    Dataset
        Modalities ``m1`` ... ``m<M>``; ``labels`` are the true classes
        (0..n_pure-1 pure, n_pure.. mixed).
    """
    for name, v in (("n_pure", n_pure), ("n_modalities", n_modalities), ("n_bins", n_bins), ("n_features", n_features), ("objects_per_class", objects_per_class)):
        if int(v) != v or v < 1:
            raise InputError(f"{name} must be a positive integer, got {v}")
    if n_mixed < 0 or 2 * n_mixed > n_pure:
        raise InputError(f"n_mixed must be between 0 and n_pure / 2 = {n_pure // 2}, got {n_mixed}")
    rng = check_random_state(random_state)
    alpha = synthetic_alpha(n_modalities, alpha_first, alpha_step)
    n_classes = n_pure + n_mixed
    # theta[c, m] : distribution of class c in modality m
    theta = np.empty((n_classes, n_modalities, n_bins))
    for m in range(n_modalities):
        a = max(alpha[m], 1e-3)
        theta[:n_pure, m] = rng.dirichlet(np.full(n_bins, a), size=n_pure)
    for i in range(n_mixed):
        theta[n_pure + i] = 0.5 * (theta[2 * i] + theta[2 * i + 1])
    if n_objects is None:
        labels = np.repeat(np.arange(n_classes), objects_per_class)
    else:
        if int(n_objects) != n_objects or n_objects < 1:
            raise InputError(f"n_objects must be a positive integer, got {n_objects}")
        per = -(-int(n_objects) // n_classes)
        labels = np.repeat(np.arange(n_classes), per)[: int(n_objects)]
    J = labels.shape[0]
    names = [f"m{m + 1}" for m in range(n_modalities)]
    counts = {}
    for m, name in enumerate(names):
        p = theta[labels, m]
        counts[name] = rng.multinomial(n_features, p).astype(np.int64)
    ids = [f"object{j + 1:02d}" for j in range(J)]
    ds = Dataset(tuple(names), counts, ids, labels, {}, None, source="synthetic")
    ds.class_distributions = theta  # the planted truth, for tests and figures
    ds.n_pure = n_pure
    return ds


def bundled_actions(
    objects_per_class: int = 10,
    n_bins: int = 10,
    n_features: int = 50,
    concentration: float = 0.2,
    fine_concentration: float = 1.0,
    random_state=None,
) -> Dataset:
    """Synthetic data whose actions each yield two modalities, built so that bundling matters.

    Six classes in two groups (``class // 3``). Modalities:

    * ``start``: the same distribution for every class (observed first; no information);
    * ``coarse1``, ``coarse2``: depend only on the group (the two are redundant:
      each alone tells the group, together they tell nothing more);
    * ``fine``: a distribution of its own for every class, flatter
      (``fine_concentration``): it tells the classes apart, but not surely;
    * ``noise1``, ``noise2``, ``noise3``: the same for every class.

    Actions: ``tap`` yields (coarse1, coarse2), ``squeeze`` yields (fine,
    noise1), ``wave`` yields (noise2, noise3). Treated as separate actions,
    the modalities of ``tap`` look worth about twice one bit (2 log 2 = 1.39
    nats) while their joint value is one bit (log 2 = 0.69); ``squeeze`` is
    worth somewhere between (it depends on the draw): the joint IG and the
    sum of single IGs then rank the two actions differently.

    Returns
    -------
    Dataset
        With ``labels`` (the classes) and ``actions``.
    """
    rng = check_random_state(random_state)
    labels = np.repeat(np.arange(6), objects_per_class)
    group = labels // 3

    def peaked(n):
        return rng.dirichlet(np.full(n_bins, concentration), size=n)

    flat = rng.dirichlet(np.full(n_bins, 50.0), size=4)
    coarse = [peaked(2), peaked(2)]
    fine = rng.dirichlet(np.full(n_bins, fine_concentration), size=6)
    dists = {
        "start": flat[np.zeros_like(labels)],
        "coarse1": coarse[0][group],
        "coarse2": coarse[1][group],
        "fine": fine[labels],
        "noise1": flat[np.full_like(labels, 1)],
        "noise2": flat[np.full_like(labels, 2)],
        "noise3": flat[np.full_like(labels, 3)],
    }
    counts = {m: rng.multinomial(n_features, p).astype(np.int64) for m, p in dists.items()}
    actions = {"tap": ("coarse1", "coarse2"), "squeeze": ("fine", "noise1"), "wave": ("noise2", "noise3")}
    ids = [f"object{j + 1:02d}" for j in range(labels.shape[0])]
    return Dataset(tuple(dists), counts, ids, labels, {}, actions, source="synthetic-bundled")
