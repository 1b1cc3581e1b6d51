"""The representation's workers: balancing histograms deterministically, and finding per-variable modalities.

The MHDP weighs every feature alike: a modality with 10^4 features per object
next to one with 10 decides every category alone, and with that many features
each object's own histogram outweighs any category. The paper resampled every
histogram at random to hand-set totals N^m. :mod:`mhdp.representation` chooses
with these functions (``docs/representation.md`` has the measurements):

* :func:`round_to_total` scales a histogram to ``n`` features by
  largest-remainder rounding of ``n * h / sum(h)`` -- the expected histogram of
  the paper's resampling, with no randomness (ties broken by bin index);
* :func:`balance_targets`: when the modalities' mean feature counts per object
  differ by a factor of :data:`AUTO_RATIO` or more, every modality larger than
  the median of the modalities' mean sizes is to be scaled *down* to that
  median (never up: rounding 20 features up to 100 multiplies their sampling
  noise by five);
* :func:`dispersion_targets` refines it by the spread of the histograms around
  a pilot fit's categories: a Dirichlet-multinomial precision ``c``
  (:func:`dm_precision`) gives an object of N features the information of
  N (1 + c) / (N + c) multinomial ones (its *worth*);
* :func:`one_per_variable` recognises a modality made of V variables, each
  binned into the same number of bins and giving one feature per object (e.g.
  continuous measurements put in quantile bins), modelled with one categorical
  per variable (:func:`variable_rows`, :func:`variable_blocks`).
"""

from __future__ import annotations

from math import lgamma, log

import numpy as np
from scipy.special import gammaln

__all__ = ["AUTO_RATIO", "round_to_total", "balance_targets", "dm_precision", "dispersion_targets", "one_per_variable",
           "variable_rows", "variable_blocks", "CHANCE_SHAPE"]

#: Modalities are balanced when the largest mean feature count per object is at least this many times the smallest.
AUTO_RATIO = 10.0


def round_to_total(counts, n: int, *, up: bool = True) -> np.ndarray:
    """Scale each histogram (row) to ``n`` features by largest-remainder rounding; all-zero rows stay zero.

    Parameters
    ----------
    counts : array_like of shape (d,) or (J, d)
        Non-negative integer counts.
    n : int
        The total of every non-empty row afterwards.
    up : bool, default=True
        With False, rows with fewer than ``n`` features are left as they are
        (only larger ones are scaled down).
    """
    arr = np.asarray(counts, dtype=np.int64)
    one = arr.ndim == 1
    a = np.atleast_2d(arr)
    tot = a.sum(axis=1)
    out = a.copy()
    rows = np.flatnonzero((tot > 0) & ((tot != n) if up else (tot > n)))
    if rows.size:
        x = a[rows] * (float(n) / tot[rows])[:, None]
        fl = np.floor(x).astype(np.int64)
        short = n - fl.sum(axis=1)
        # the `short` largest remainders of each row get one more (stable: ties to the lower bin)
        order = np.argsort(-(x - fl), axis=1, kind="stable")
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.arange(a.shape[1])[None, :].repeat(rows.size, axis=0), axis=1)
        out[rows] = fl + (rank < short[:, None])
    return out[0] if one else out


def balance_targets(counts: dict, ratio: float = AUTO_RATIO) -> dict:
    """The median rule: modality -> the total it is scaled down to; {} when the sizes are comparable.

    ``counts``: modality -> (J, d_m) training counts. When max / min of the
    modalities' mean features per (observing) object is at least ``ratio``,
    every modality whose mean exceeds the median of those means is scaled down
    to that median (rounded); the others are not listed (left alone).
    """
    means = {}
    for m, c in counts.items():
        t = np.asarray(c).sum(axis=1)
        t = t[t > 0]
        if t.size:
            means[m] = float(t.mean())
    if len(means) < 2 or max(means.values()) < ratio * min(means.values()):
        return {}
    target = max(1, int(round(float(np.median(list(means.values()))))))
    return {m: target for m, v in means.items() if v > target}


def _dm_loglik(pooled: np.ndarray, a: float) -> float:
    """Dirichlet-multinomial log likelihood (without the multinomial coefficients) of rows of ``pooled``."""
    d = pooled.shape[1]
    n = pooled.sum(axis=1)
    return float(np.sum(gammaln(d * a) - gammaln(n + d * a)) + np.sum(gammaln(pooled + a) - gammaln(a)))


#: :func:`one_per_variable` claims the shape only when exchangeable features would show it by chance with at most
#: this probability (all complete rows at once).
CHANCE_SHAPE = 1e-6


def one_per_variable(counts) -> int | None:
    """V when a modality is V variables of b >= 2 bins each, one feature per variable and object; else None.

    ``counts`` (J, d): no non-empty row holds more than one feature in any of
    the V consecutive blocks of b = d / V bins, where V >= 2 is the largest
    row total (as when each of V continuous measurements is put in one of b
    quantile bins; a row with fewer features misses some measurements,
    :class:`mhdp.bof.QuantileBins` with ``allow_missing``). The rows with all V
    features must be too many to show the shape by chance: V features drawn
    into the V blocks at random land one per block with probability
    V! / V^V, and that to the power of the number of complete rows must be at
    most :data:`CHANCE_SHAPE` (so V = 2 needs 20 complete objects, V = 3 ten,
    V = 10 two). A bag-of-features histogram practically never has that shape,
    so the test is safe to run on any data; set ``MHDP(variables=...)`` where
    it is too cautious.
    """
    c = np.asarray(counts)
    if c.ndim != 2:
        return None
    tot = c.sum(axis=1)
    rows = c[tot > 0]
    if rows.shape[0] < 2:
        return None
    V = int(rows.sum(axis=1).max())
    d = c.shape[1]
    if V < 2 or d % V or d // V < 2:
        return None
    if np.any(rows.reshape(rows.shape[0], V, d // V).sum(axis=2) > 1):
        return None
    complete = int(np.sum(rows.sum(axis=1) == V))
    log_chance = lgamma(V + 1) - V * log(V)  # log(V! / V^V) < 0
    return V if complete * log_chance <= log(CHANCE_SHAPE) else None


def variable_rows(pooled, variables) -> np.ndarray:
    """Rows (n, d) of a modality of ``variables`` variables as (n * V, d / V) rows, one per variable (V None: as is).

    The marginal likelihood of a modality with one categorical per variable
    is the sum over these rows of the Dirichlet-multinomial of each.
    """
    a = np.asarray(pooled)
    if not variables or variables == 1:
        return a
    return a.reshape(a.shape[0] * int(variables), a.shape[1] // int(variables))


def variable_blocks(a, variables) -> list:
    """The columns of ``a`` (n, d) as V consecutive (n, d / V) views, one per variable (V None: ``[a]``)."""
    if not variables or variables == 1:
        return [a]
    b = a.shape[1] // int(variables)
    return [a[:, i * b:(i + 1) * b] for i in range(int(variables))]


def dm_precision(counts, assign) -> float:
    """Method-of-moments precision ``c`` of a Dirichlet-multinomial spread of histograms around their categories.

    ``counts`` (J, d), ``assign`` (J,) the category of each object. With
    p_j = x_j / N_j and theta_k the pooled proportions of category k, a
    Dirichlet-multinomial of precision c has E ||p_j - theta_k||^2 =
    e_j (N_j + c) / (1 + c), e_j = (1 - ||theta_k||^2) / N_j (c = inf: the
    multinomial). Solving sum_j ||p_j - theta_k||^2 = sum_j e_j (N_j + c) /
    (1 + c) for c gives ``(A - O) / (O - E)`` with O the observed sum, A =
    sum e_j N_j and E = sum e_j; ``inf`` when O <= E (no more spread than
    multinomial noise), 0 when O >= A (as spread as single draws).
    """
    c = np.asarray(counts, dtype=np.float64)
    assign = np.asarray(assign)
    n = c.sum(axis=1)
    keep = n > 0
    c, n, assign = c[keep], n[keep], assign[keep]
    observed = 0.0
    e = np.zeros(n.shape[0])
    for k in np.unique(assign):
        idx = assign == k
        theta = c[idx].sum(axis=0) / c[idx].sum()
        observed += float(np.sum((c[idx] / n[idx, None] - theta) ** 2))
        e[idx] = (1.0 - float(np.sum(theta**2))) / n[idx]
    A = float(np.sum(e * n))
    E = float(np.sum(e))
    if observed <= E:
        return float("inf")
    if observed >= A:
        return 0.0
    return (A - observed) / (observed - E)


def dispersion_targets(counts: dict, assign, base: dict, every: bool = False, median_floor: bool = False) -> dict:
    """``balance="dispersion"``: each modality of ``base`` (:func:`balance_targets`) scaled down to at most its
    worth.

    A modality of ``base`` with mean N features per object and precision c
    (:func:`dm_precision` against ``assign``) gets the total
    ``max(base[m], round(N (1 + c) / (N + c)))``, and is left whole (not
    listed) when that is at least N, and always when c is infinite (before
    round 8 such a modality was capped at its rounded mean size, so objects
    above the mean lost a few features).
    With ``every`` every modality of ``counts`` is scaled to its worth, with no
    floor but one feature. With ``median_floor`` as well (the ``"worth-median"``
    branch of ``balance="adaptive"``) every modality is scaled to its worth but
    not below the median of the modalities' worths (nor above its own size): the
    floor is in units of information, where ``"dispersion"``'s is in features.
    """
    out = {}
    worth = {}
    for m in (counts if every else base):
        t = np.asarray(counts[m]).sum(axis=1)
        if not np.any(t > 0):
            continue
        mean = float(t[t > 0].mean())
        c = dm_precision(counts[m], assign)
        worth[m] = (mean, mean if not np.isfinite(c) else mean * (1.0 + c) / (mean + c))
    if every and median_floor and worth:
        floor = float(np.median([w for _, w in worth.values()]))
        floors = {m: min(floor, mean) for m, (mean, _) in worth.items()}
    else:
        floors = {m: (1 if every else base[m]) for m in worth}
    for m, (mean, w) in worth.items():
        if w >= mean:  # no more spread than multinomial noise (c infinite): worth every feature, left whole
            continue
        total = max(1, int(round(max(w, floors[m]))))
        if total < mean:
            out[m] = total
    return out
