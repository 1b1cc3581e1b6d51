"""How a decision among actions is taken from Monte Carlo estimates: settings, outcome and the refinement loop.

* :class:`AdaptiveMC` -- how many posterior samples an IG evaluation, and a
  decision, uses (:data:`DECISION_MC`, :data:`STABLE_MC`);
* :class:`Decided` -- the outcome of a decision;
* :func:`decision_loop` -- more recognitions for the actions in contention
  while the best is not separated, then the tie rule; with the helpers that
  average draws (:func:`mean_estimate`), pair differences within a draw
  (:func:`paired_difference`) and combine independent models' estimates
  (:func:`combine`, :func:`ensemble_difference`).

The decision of :class:`mhdp.active.ActivePerception` (over C >= 1 models) and
the objectives (:mod:`mhdp.objectives`) import this module; it imports neither.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._validation import is_int, is_real
from .errors import InputError
from .infogain import IGEstimate, _stderr

__all__ = ["AdaptiveMC", "DECISION_MC", "STABLE_MC", "Decided", "decision_loop", "contenders", "paired_difference",
           "mean_estimate", "combine", "ensemble_difference", "draw_value"]


@dataclasses.dataclass(frozen=True)
class AdaptiveMC:
    """Adaptive Monte Carlo: how many posterior samples an IG evaluation, and a decision, uses.

    *Per evaluation.* An evaluation starts on the first ``k_min`` samples
    (taken evenly from every chain) and doubles them until its standard
    error is at most ``target_se`` nats, or, when its result is about to be
    compared with a known value (the best gain so far, or the next bound of
    lazy greedy), until the comparison is settled: the value lies more than
    ``z`` standard errors from it. It never uses more than the recognition's
    K samples. ``k_min=None`` uses all K samples for every evaluation.

    *Per decision* (``max_draws > 1``). Once the actions of a step have been
    evaluated (every remaining one for greedy; for lazy greedy those it
    evaluated at the step), the step's choice is *settled* when the best action's gain
    exceeds every other's by more than ``z`` standard errors of their
    difference (the two gains come from the same posterior samples, so the
    difference is paired: the chain's noise they share cancels). While it is
    not (before the cap: by ``z_stop`` standard errors), further independent
    recognitions of the object (K samples each, fresh chains and fresh
    virtual observations, see :meth:`RecognitionCache.redraw`) are drawn for
    the actions still in contention -- 4 draws, then 8, 16, ... up to
    ``max_draws`` -- and each gain is the mean over its draws
    (:meth:`ActivePerception.decide`). Clear choices
    cost one recognition, as without it; only near-ties draw more. Actions
    still within ``z`` standard errors of the best at the cap are a
    statistical tie -- equally good within the estimator's error -- and with
    ``break_ties`` the tie is broken deterministically: the cheapest action,
    then the first in the action order (without it, the highest estimate
    wins, as with ``max_draws=1``). Actions whose gain falls short of the
    best by less than the share ``indifference`` of the best gain are tied
    too (a practical tie: whichever is taken, at most that share is lost),
    whether or not the estimator can tell them apart; they draw no extra
    recognitions.

    Parameters
    ----------
    target_se : float, default=0.02
    k_min : int or None, default=500
    z : float, default=2.0
    max_draws : int, default=1
        Most recognitions of K samples one decision may use (1: only the
        object's own recognition; the decision is the highest estimate).
    break_ties : bool, default=True
        The tie rule above (only with ``max_draws > 1``).
    z_stop : float, default=3.0
        Before the cap a decision stops drawing only when the best action
        leads every other by ``max(z, z_stop)`` standard errors (a stricter
        bar for the early looks of a sequential test: a lead of 2 SE on one
        recognition is too often a chance one); at the cap ``z`` separates.

    See Also
    --------
    DECISION_MC : the default of :class:`mhdp.session.Session` and
        :func:`mhdp.protocol.evaluate`.
    """

    target_se: float = 0.02
    k_min: int | None = 500
    z: float = 2.0
    max_draws: int = 1
    break_ties: bool = True
    z_stop: float = 3.0
    indifference: float = 0.0

    def __post_init__(self):
        k_ok = self.k_min is None or (is_int(self.k_min) and self.k_min >= 2)
        d_ok = is_int(self.max_draws) and 1 <= self.max_draws <= 1024
        i_ok = is_real(self.indifference) and math.isfinite(self.indifference) and 0 <= self.indifference < 1
        if not (self.target_se > 0 and k_ok and self.z > 0 and d_ok and self.z_stop > 0 and i_ok):
            raise InputError("adaptive Monte Carlo needs target_se > 0, k_min >= 2 (or None), z > 0, z_stop > 0, "
                             f"1 <= max_draws <= 1024 and 0 <= indifference < 1, got {self}")

    @property
    def decides(self) -> bool:
        """True when decisions draw more recognitions for near-ties (``max_draws > 1``)."""
        return self.max_draws > 1


#: The default of :class:`mhdp.session.Session`, :func:`mhdp.protocol.evaluate` and :func:`plan`: every
#: evaluation uses all K samples; a step whose best action does not lead the others by 3 standard errors of
#: the paired difference draws 4, 8, then 16 recognitions (only for the actions in contention); at 16 the
#: actions within 2 standard errors of the best are a tie, broken by cost, then action order. The paper's
#: reproductions (:mod:`mhdp.experiments`) pass ``mc=None``.
DECISION_MC = AdaptiveMC(k_min=None, z=2.0, max_draws=16)

#: :data:`DECISION_MC` that also treats gains within 5% of the best as a tie (broken by cost, then action order):
#: for decisions that must be reproducible across training seeds, with an ensemble of fitted models
#: (``Session(fit_ensemble(data, 4), ..., mc=STABLE_MC)``; ``bench/README.md``, ``bench_stability.py``). Each
#: decision gives up at most 5% of the best expected gain.
STABLE_MC = AdaptiveMC(k_min=None, z=2.0, max_draws=16, indifference=0.05)


@dataclasses.dataclass(frozen=True)
class Decided:
    """The outcome of :meth:`ActivePerception.decide`.

    Attributes
    ----------
    action : str
        The chosen action.
    estimates : dict
        Action -> :class:`~mhdp.infogain.IGEstimate`, the mean over the
        action's draws (``n_samples`` counts them all); the standard error is
        the larger of the one from the within-draw errors and the spread
        between the draws.
    draws : dict
        Action -> number of recognitions its gain was averaged over.
    tied : tuple of str
        Empty when the choice is settled; else the actions within ``z``
        standard errors of the best at the cap, or closer to it than the share
        ``AdaptiveMC.indifference`` of its gain (in action order), among which
        the tie rule chose.
    gaps : dict
        Action -> ``(gap, stderr)``: how far its (weighted) gain lies below
        the best estimate's, over their common draws, and the standard error
        of that paired difference; the best action itself is left out. An
        action is tied when ``gap <= z * stderr``.
    best : str
        The action of highest estimate (``action`` unless the tie rule chose
        another).
    """

    action: str
    estimates: dict
    draws: dict
    tied: tuple = ()
    gaps: dict = dataclasses.field(default_factory=dict)
    best: str = ""


def mean_estimate(draws) -> IGEstimate:
    """The mean of an action's gains over independent draws; the error includes their spread."""
    ests = [d[0] for d in draws]
    if len(ests) == 1:
        return ests[0]
    vals = np.array([e.value for e in ests])
    within = math.sqrt(sum(e.stderr**2 for e in ests)) / len(ests)
    between = float(np.std(vals, ddof=1)) / math.sqrt(len(ests))
    return IGEstimate(float(vals.mean()), max(within, between), int(sum(e.n_samples for e in ests)),
                      int(max(e.n_distinct for e in ests)))


def paired_difference(da, db, wa, wb):
    """Mean and standard error of ``wa * gain_a - wb * gain_b`` over their common draws (paired within each)."""
    n = min(len(da), len(db))
    diffs, ses = [], []
    for (ea, pa, nb), (eb, pb, _) in zip(da[:n], db[:n]):
        diffs.append(wa * ea.value - wb * eb.value)
        if pa is not None and pb is not None and pa.shape == pb.shape:
            ses.append(_stderr(wa * pa - wb * pb, True, nb))
        elif pa is None and pb is None:
            ses.append(0.0)
        elif pa is None:
            ses.append(wb * eb.stderr)
        elif pb is None:
            ses.append(wa * ea.stderr)
        else:  # unpaired (different samples): conservative
            ses.append(math.hypot(wa * ea.stderr, wb * eb.stderr))
    se = math.sqrt(sum(x * x for x in ses)) / n
    if n >= 2:
        se = max(se, float(np.std(diffs, ddof=1)) / math.sqrt(n))
    return float(np.mean(diffs)), se


def contenders(actions, draws, w, z, value=lambda d: d[0].value, difference=None):
    """The action of highest mean (weighted) gain -- the first on exact ties -- and those not ``z`` SE below it.

    ``value(draw)`` is a draw's gain and ``difference(da, db, wa, wb)`` the
    mean and SE of a weighted difference over common draws (default
    :func:`paired_difference`); an ensemble passes its own.
    """
    difference = paired_difference if difference is None else difference
    means = {a: w[a] * float(np.mean([value(d) for d in draws[a]])) for a in actions}
    best = actions[0]
    for a in actions[1:]:
        if means[a] > means[best]:
            best = a
    rest, gaps = [], {}
    for a in actions:
        if a == best:
            continue
        d, se = difference(draws[best], draws[a], w[best], w[a])
        gaps[a] = (d, se)
        if not d > z * se:
            rest.append(a)
    return best, rest, gaps, means[best]


def decision_loop(actions, mc: AdaptiveMC, costs, draws, evaluate, contenders, exact, result):
    """The refinement loop of a decision (:meth:`mhdp.active.ActivePerception.decide`, over C >= 1 models).

    ``draws`` maps each action to its draws so far (one each to start);
    ``evaluate(a, r)`` appends draw ``r`` of action ``a``; ``contenders(z)``
    returns ``(best, rest, gaps, best's mean)`` (see :func:`contenders`); ``exact(group)``
    says whether the last draws of those actions are exact values;
    ``result(choice, best, tied, gaps)`` builds the answer.
    """
    n = 1
    while True:
        last = n >= mc.max_draws
        # before the cap a decision stops only on a clear lead (z_stop); at the cap z separates
        best, rest, gaps, top = contenders(mc.z if last else max(mc.z, mc.z_stop))
        if not rest:
            break
        group = [a for a in actions if a == best or a in rest]
        done = exact(group)
        if done:
            best, rest, gaps, top = contenders(mc.z)
            if not rest:
                break
        if last or done:
            break
        # the first refinement draws three more (a spread between draws has some degrees of freedom), then doubles
        new = min(4 if n == 1 else 2 * n, mc.max_draws)
        for r in range(n, new):
            for a in group:
                if len(draws[a]) == r:
                    evaluate(a, r)
        n = new
    if not mc.break_ties:
        return result(best, best, tuple(a for a in actions if a == best or a in rest) if rest else (), gaps)
    # statistical ties (within z SE at the end), and practical ones (less than a share ``indifference`` of the
    # best gain below it)
    margin = mc.indifference * top
    tied = tuple(a for a in actions if a == best or a in rest or (a in gaps and gaps[a][0] < margin))
    if len(tied) < 2:
        return result(best, best, (), gaps)
    cost = (lambda a: float(costs[a])) if costs is not None else (lambda a: 1.0)
    return result(min(tied, key=lambda a: (cost(a), actions.index(a))), best, tied, gaps)



def combine(ests) -> IGEstimate:
    """The mean of independent estimates (one per model): SE = sqrt(sum se_c^2) / C."""
    if len(ests) == 1:
        return ests[0]
    c = len(ests)
    return IGEstimate(float(sum(e.value for e in ests) / c), float(math.sqrt(sum(e.stderr**2 for e in ests)) / c),
                      int(sum(e.n_samples for e in ests)), int(max(e.n_distinct for e in ests)))


def draw_difference(ea, eb, wa, wb):
    """One draw's ``wa * IG_bar(a) - wb * IG_bar(b)`` and its standard error (paired within each model)."""
    parts = [paired_difference([pa], [pb], wa, wb) for pa, pb in zip(ea, eb)]
    c = len(parts)
    if c == 1:
        return parts[0]
    return sum(d for d, _ in parts) / c, math.sqrt(sum(s * s for _, s in parts)) / c


def ensemble_difference(da, db, wa, wb):
    """Mean and standard error of the weighted difference over the common draws (as :func:`paired_difference`)."""
    n = min(len(da), len(db))
    per = [draw_difference(ea, eb, wa, wb) for ea, eb in zip(da[:n], db[:n])]
    diffs = [d for d, _ in per]
    se = math.sqrt(sum(s * s for _, s in per)) / n
    if n >= 2:
        se = max(se, float(np.std(diffs, ddof=1)) / math.sqrt(n))
    return float(np.mean(diffs)), se


def draw_value(entry) -> float:
    """IG_bar of one draw: the mean over the models."""
    if len(entry) == 1:
        return entry[0][0].value
    return sum(e[0].value for e in entry) / len(entry)
