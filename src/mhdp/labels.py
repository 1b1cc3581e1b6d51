"""Labels of the training objects, seen through the model's categories.

The MHDP forms categories without labels, and they need not match the labels
one to one: a label whose objects vary (several hands writing one digit) may be
spread over several categories, and similar labels may share one. When the
training data has labels (``labels.csv``, kept in ``model.training_labels_``),
:func:`label_table` estimates ``P(label | category)`` from the training objects'
category posteriors; then

- ``LabelTable.posterior(recognition)`` is a new object's label posterior
  ``P(l | X) = sum_k P(k | X) P(l | k)``, and ``predict`` its most probable label;
- ``ActivePerception(model, target="labels")`` ranks actions by the information
  they are expected to give about the label (:func:`mhdp.infogain.label_information_gain`)
  instead of about the category.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._balance import _dm_loglik, variable_blocks, variable_rows
from ._validation import check_int, check_real
from .errors import InputError

__all__ = ["LabelTable", "label_table", "loo_label_scores", "label_evidence", "mean_label_posterior", "TARGETS",
           "SMOOTHING_GRID", "TEMPER_GRID", "fit_temperature", "temper_emissions"]

#: What the information gain is about: the object's category (the paper) or its label.
TARGETS = ("category", "labels")
#: The smoothings ``label_table(smoothing="loo")`` chooses from (pseudo-objects per category).
SMOOTHING_GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
#: The temperatures ``fit_temperature`` chooses from, largest first (ties keep the larger): 0.05 .. 1, log-spaced.
TEMPER_GRID = tuple(float(x) for x in np.exp(np.linspace(0.0, np.log(0.05), 10)))
#: Elements of the (objects, C + 1, bins) arrays ``fit_temperature`` holds at a time.
_TEMPER_CHUNK = 2_000_000


def temper_emissions(emissions, tau: float, variables=None) -> np.ndarray:
    """Emissions (C+1, d) flattened to ``theta ** tau``, renormalised per categorical (per variable block).

    ``tau`` = 1 returns them unchanged; the last row (a new category, uniform
    per block) stays uniform.
    """
    e = np.asarray(emissions, dtype=np.float64)
    if tau == 1.0:
        return e
    out = []
    for block in variable_blocks(e, variables):
        f = block**tau
        out.append(f / f.sum(axis=1, keepdims=True))
    return np.concatenate(out, axis=1)


@dataclass(frozen=True)
class LabelTable:
    """``P(label | category)`` of a fitted model.

    Attributes
    ----------
    labels : ndarray of shape (L,)
        The label values, sorted.
    prob : ndarray of shape (C+1, L)
        Row k: ``P(l | category k)``; the last row (a new category) is the
        labels' overall frequencies among the training objects.
    smoothing : float
        The pseudo-objects per category used (chosen by leave-one-out with
        ``smoothing="loo"``).
    """

    labels: np.ndarray
    prob: np.ndarray
    smoothing: float = 1.0

    def posterior(self, recognition) -> np.ndarray:
        """Label posterior ``P(l | X)`` of a :class:`~mhdp.model.Recognition` (or of a category posterior array)."""
        p = np.asarray(getattr(recognition, "posterior", recognition), dtype=np.float64)
        if p.ndim != 1 or p.shape[0] != self.prob.shape[0]:
            raise InputError(f"a category posterior of length {self.prob.shape[0]} (C+1) is needed, got shape {p.shape}")
        out = p @ self.prob
        return out / out.sum()

    def predict(self, recognition) -> int:
        """The most probable label of a recognised object."""
        return int(self.labels[int(np.argmax(self.posterior(recognition)))])


def _training_labels(model, labels):
    """The training objects' labels (``labels`` or ``model.training_labels_``), checked, and the mask of labelled ones."""
    if labels is None:
        labels = getattr(model, "training_labels_", None)
        if labels is None:
            raise InputError("the model has no training labels (its training data had no labels.csv); "
                             "give labels=, or use the category as the target")
    lab = np.asarray(labels)
    j = len(model.object_ids_)
    if lab.shape != (j,) or not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must hold one integer label per training object ({j}), got shape {lab.shape}")
    known = lab >= 0
    if not known.any():
        raise InputError("no training object has a label (all are -1)")
    return lab, known


def _label_onehot(model, labels):
    """The labelled training objects' category posteriors (n, C), one-hot labels (n, L), label values, frequencies."""
    lab, known = _training_labels(model, labels)
    values, inv = np.unique(lab[known], return_inverse=True)
    onehot = np.zeros((int(known.sum()), values.size))
    onehot[np.arange(inv.size), inv] = 1.0
    return model.category_posterior_[known], onehot, values, onehot.mean(axis=0)


def loo_label_scores(model, labels=None, grid=SMOOTHING_GRID) -> np.ndarray:
    """Leave-one-out log score of the training labels for each smoothing of ``grid``.

    Entry ``i`` is ``sum_j log sum_k P(k | j) P_{-j}(l_j | k)``, where
    ``P_{-j}`` is :func:`label_table` with smoothing ``grid[i]`` built
    without object ``j`` (a category holding only ``j`` falls back to the
    labels' overall frequencies, also without ``j``). The categories'
    posteriors are the fitted model's: only the label table leaves ``j``
    out, not the fit.
    """
    model._check_fitted()
    post, onehot, _, _ = _label_onehot(model, labels)
    out = np.empty(len(grid))
    for i, s in enumerate(grid):
        p, _ = _loo_own_label(post, onehot, check_real("smoothing", s, minimum=0.0))
        out[i] = float(np.sum(np.log(np.maximum(np.sum(post * p, axis=1), 1e-300))))
    return out


def _loo_own_label(post, onehot, s):
    """``(P_{-j}(l_j | k) as (n, C), f_{-j}(l_j) as (n,))``: each labelled object's own label under the label table
    of smoothing ``s`` built without it (its label's frequency, its share of every row and its label's cell left
    out; a category holding only ``j`` falls back to the frequency)."""
    inv = np.argmax(onehot, axis=1)
    freq_own = (onehot.sum(axis=0)[inv] - 1.0) / max(inv.size - 1, 1)
    num = (post.T @ onehot)[:, inv].T - post + s * freq_own[:, None]  # (n, C): object j, category k
    den = post.sum(axis=0)[None, :] - post + s
    fallback = np.broadcast_to(freq_own[:, None], num.shape)
    return np.where(den > 1e-9, np.clip(num, 0.0, None) / np.maximum(den, 1e-9), fallback), freq_own


def label_table(model, labels=None, smoothing="loo") -> LabelTable:
    """Estimate ``P(label | category)`` from the training objects.

    Parameters
    ----------
    model : MHDP
        A fitted model.
    labels : array_like of int, shape (J,), optional
        The training objects' labels (-1: none); default
        ``model.training_labels_``.
    smoothing : float or "loo", default="loo"
        Pseudo-objects per category, spread as the labels' overall
        frequencies: ``P(l | k) = (sum_j P(k | j) [l_j = l] + s f_l) /
        (sum_j P(k | j) [l_j >= 0] + s)``, with ``P(k | j)`` the training
        object's category posterior (``model.category_posterior_``). A
        category with few labelled objects falls back towards the overall
        frequencies. ``"loo"``: the value of :data:`SMOOTHING_GRID` with the
        best leave-one-out log score of the training labels
        (:func:`loo_label_scores`; the first of equal ones). On the
        benchmarks of ``bench/bench_realdata.py`` it chose 0.01-0.3: one
        pseudo-object per category over-smoothed, most where categories hold
        1-3 objects.

    Returns
    -------
    LabelTable

    Raises
    ------
    InputError
        When there are no labels, or they do not match the training objects.
    """
    model._check_fitted()
    if isinstance(smoothing, str):
        if smoothing != "loo":
            raise InputError(f"smoothing must be a number >= 0 or 'loo', got {smoothing!r}")
        smoothing = float(SMOOTHING_GRID[int(np.argmax(loo_label_scores(model, labels)))])
    smoothing = check_real("smoothing", smoothing, minimum=0.0)
    post, onehot, values, freq = _label_onehot(model, labels)
    counts = post.T @ onehot  # (C, L)
    counts = counts + smoothing * freq[None, :]
    total = counts.sum(axis=1, keepdims=True)
    prob = np.where(total > 0, counts / np.where(total > 0, total, 1.0), freq[None, :])
    prob = np.vstack([prob, freq[None, :]])
    return LabelTable(values.astype(np.int64), prob, float(smoothing))


def _pooled_log_evidence(counts, assign, alpha, variables=None) -> float:
    """log p(features | partition) of one modality: each group's pooled features under a symmetric Dirichlet(alpha)
    (per variable for a modality of several variables)."""
    groups = np.unique(assign, return_inverse=True)[1]
    pooled = np.zeros((int(groups.max()) + 1, counts.shape[1]))
    np.add.at(pooled, groups, counts)
    return _dm_loglik(variable_rows(pooled, variables), alpha)


def label_evidence(model, labels=None) -> dict:
    """Per modality, how strongly its training histograms favour the labels' partition over the fitted one (nats).

    For modality ``m``: log p(X^m | the labelled objects grouped by label)
    minus log p(X^m | the same objects grouped by their training category
    (``training_argmax_``)), each group's features pooled under the model's
    emission prior, a symmetric Dirichlet of ``alpha0^m / w^m`` on the counts
    the model was fitted on (``training_counts_``: after resampling and
    balancing; the weight enters as it does in the sampler, whose factors
    ``n + alpha0 + r w`` are those of a Dirichlet(alpha0 / w) on unweighted
    counts, up to factors of ``w`` that cancel). Positive: the modality's
    evidence prefers the labels; negative: it prefers the categories found. The
    tables and the prior on partitions are left out, so the sum is not the
    model's log joint, but the signs say which modality pulls the categories
    away from the labels (``mhdp info``).

    Parameters
    ----------
    model : MHDP
        A fitted model.
    labels : array_like of int, shape (J,), optional
        The training objects' labels (-1: none, left out); default
        ``model.training_labels_``.

    Returns
    -------
    dict
        Modality -> log evidence ratio (float).
    """
    model._check_fitted()
    lab, known = _training_labels(model, labels)
    fitted = np.asarray(model.training_argmax_)[known]
    variables = getattr(model, "variables_", None) or {}
    out = {}
    for m in model.modalities_:
        x = np.asarray(model.training_counts_[m], dtype=np.float64)[known]
        alpha = float(model.alpha0_[m]) / float(model.weights_[m])
        v = variables.get(m)
        out[m] = _pooled_log_evidence(x, lab[known], alpha, v) - _pooled_log_evidence(x, fitted, alpha, v)
    return out


def mean_label_posterior(tables, recognitions) -> np.ndarray:
    """The label posterior of an ensemble: the mean over its models of ``tables[c].posterior(recognitions[c])``.

    Labels, unlike categories, are shared by models fitted on the same data,
    so their posteriors can be averaged.

    Parameters
    ----------
    tables : sequence of LabelTable
        One per model (:func:`label_table`), on the same label values.
    recognitions : sequence of Recognition or array
        One per model: its recognition of the object (or its category posterior).

    Returns
    -------
    ndarray of shape (L,)
        ``P(l | X)`` for ``l`` in ``tables[0].labels``.

    Raises
    ------
    InputError
        When the tables are on different labels, or their number differs from the recognitions'.
    """
    tables, recognitions = check_label_tables(tables), list(recognitions)
    if len(tables) != len(recognitions):
        raise InputError(f"one label table per recognition is needed, got {len(tables)} and {len(recognitions)}")
    return np.mean([t.posterior(r) for t, r in zip(tables, recognitions)], axis=0)


def check_label_tables(tables) -> list:
    """The label tables of an ensemble's models as a list, checked: at least one, all on the same label values."""
    tables = list(tables)
    if not tables:
        raise InputError("at least one label table is needed")
    values = tables[0].labels
    if any(not np.array_equal(t.labels, values) for t in tables[1:]):
        raise InputError("the models of the ensemble were fitted on different labels")
    return tables


def _loo_view_loglik(model, m, known, taus) -> np.ndarray:
    """(len(taus), n, C+1): each labelled training object's modality-``m`` log-likelihood under every category,
    the object left out of the category counts (its share ``P(k | j)`` of its features), emissions tempered."""
    i = list(model.modalities_).index(m)
    off = model._bin_offset
    C = model.n_categories_
    cnt = np.maximum(np.asarray(model.category_counts_, dtype=np.float64)[:, off[i]:off[i + 1]], 0.0)
    x = np.asarray(model.training_counts_[m], dtype=np.float64)[known]
    post = np.asarray(model.category_posterior_, dtype=np.float64)[known][:, :C]
    v = (getattr(model, "variables_", None) or {}).get(m) or 1
    d = x.shape[1]
    b = d // v
    a0 = float(model.alpha0_[m])
    w = float(model.weights_[m])
    n = x.shape[0]
    out = np.empty((len(taus), n, C + 1))
    # a new category: uniform per block whatever the temperature
    out[:, :, C] = -np.log(b) * x.sum(axis=1)[None, :]
    step = max(1, _TEMPER_CHUNK // max(1, C * d))
    for s in range(0, n, step):
        xs, ps = x[s:s + step], post[s:s + step]
        loo = np.maximum(cnt[None] - w * ps[:, :, None] * xs[:, None, :], 0.0) + a0  # (n_s, C, d)
        logt = np.log(loo).reshape(xs.shape[0], C, v, b)
        logt = logt - np.log(np.exp(logt).sum(axis=3, keepdims=True))  # the LOO emissions, per block
        xb = xs.reshape(xs.shape[0], 1, v, b)
        nblk = xb.sum(axis=3)  # (n_s, 1, v) features per block
        for t, tau in enumerate(taus):
            z = tau * logt
            zmax = z.max(axis=3, keepdims=True)
            lognorm = (zmax + np.log(np.exp(z - zmax).sum(axis=3, keepdims=True)))[..., 0]  # (n_s, C, v)
            out[t, s:s + step, :C] = np.sum(xb * z, axis=(2, 3)) - np.sum(nblk * lognorm, axis=2)
    return out


def fit_temperature(model, labels=None, grid=TEMPER_GRID, n_rounds: int = 3, rule: str = "one-se") -> dict:
    """Per modality, a likelihood temperature chosen by the leave-one-out log score of the training labels.

    The MHDP takes an object's features as independent draws from its
    category's emissions. Measurements that move together within one modality
    (several measurements of one thing, or a histogram whose bins vary
    together between objects of one category) then count as more evidence
    than they are, and the category posterior, the label posterior and the
    information gain of that modality are all overconfident: greedy active
    perception favours the modality with the most such features. Tempering
    flattens each category's emissions to ``theta ** tau`` (renormalised per
    categorical; :func:`mhdp._balance.temper_emissions`), so that each feature tells less.

    ``tau^m`` is chosen by coordinate ascent over ``grid`` (``n_rounds``
    rounds over the modalities, from 1). With ``rule="one-se"`` (the
    default) each step keeps the largest temperature whose score is within
    one standard error (over the objects) of the best: a few dozen objects
    rarely tell temperatures apart, and the plain best (``rule="best"``)
    then follows the noise, and the decisions with it (bench/README
    "Round 7"). The score is
    ``sum_j log sum_k P_tau(k | X_j) P_{-j}(l_j | k)`` over the labelled
    training objects, where ``P_tau(k | X_j)`` is proportional to
    ``M_k prod_m prod_features theta_{-j,k}^tau`` (all of the object's
    features at one category, the categories' emissions without the object's
    share ``P(k | X_j)`` of its features, ``M_k`` less that share of one
    table, a new category with ``gamma``) and ``P_{-j}`` is the model's label
    table (:func:`label_table`, its leave-one-out smoothing) without the
    object. An approximation of leaving the object out of the fit, which
    would need a refit per object. It costs about J C D len(grid) operations
    for J labelled objects, C categories and D bins in all (0.3 s for the
    mfeat benchmark's 200 objects, 7 categories and 1,228 bins; a fit there
    takes 5 s), held to about 2e6 elements at a time.

    Parameters
    ----------
    model : MHDP
        A fitted model (its temperature is ignored: the score uses the fitted counts).
    labels : array_like of int, shape (J,), optional
        The training objects' labels (-1: none, left out); default ``model.training_labels_``.
    grid : sequence of float, default=TEMPER_GRID
        Candidate temperatures in (0, 1], in order of preference for ties (equal to rounding).
    n_rounds : int, default=3
    rule : {"one-se", "best"}, default="one-se"

    Returns
    -------
    dict
        Modality -> tau (float in ``grid``, or 1.0).
    """
    model._check_fitted()
    if rule not in ("best", "one-se"):
        raise InputError(f"rule must be 'best' or 'one-se', got {rule!r}")
    grid = [check_real("temperature", t, minimum=1e-6) for t in grid]
    if not grid or max(grid) > 1.0:
        raise InputError(f"temperatures must be in (0, 1], got {list(grid)}")
    _, known = _training_labels(model, labels)
    table = label_table(model, labels)
    post, onehot, _, _ = _label_onehot(model, labels)
    C = model.n_categories_
    n = post.shape[0]
    p_own, freq_own = _loo_own_label(post, onehot, table.smoothing)
    p_own = np.concatenate([p_own, freq_own[:, None]], axis=1)  # a new category: the labels' frequencies
    tables = np.asarray(model.category_tables_, dtype=np.float64)[None, :C] - post
    log_prior = np.log(np.concatenate([np.maximum(tables, 1e-3), np.full((n, 1), float(model.gamma_))], axis=1))
    mods = list(model.modalities_)
    ll = {m: _loo_view_loglik(model, m, known, grid) for m in mods}

    def scores(idx):  # per object
        z = log_prior + sum(ll[m][idx[m]] for m in mods)
        z = z - z.max(axis=1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(axis=1, keepdims=True)
        return np.log(np.maximum(np.sum(p * p_own, axis=1), 1e-300))

    idx = {m: int(np.argmax(grid)) for m in mods}  # from the largest temperature (1: the model as fitted)
    for _ in range(check_int("n_rounds", n_rounds, minimum=1)):
        for m in mods:
            per = np.array([scores({**idx, m: t}) for t in range(len(grid))])  # (grid, n): per object
            tot = per.sum(axis=1)
            best = int(np.argmax(tot))
            slack = 1e-9 * (1.0 + abs(tot[best]))  # equal to rounding
            if rule == "one-se" and n > 1:  # the standard error of each total's difference from the best
                slack = slack + np.sqrt(n) * np.std(per - per[best], axis=1, ddof=1)
            # the first within the slack: grid order is the preference
            idx[m] = int(np.flatnonzero(tot >= tot[best] - slack)[0])
    return {m: float(grid[idx[m]]) for m in mods}
