"""Choosing which actions (modalities) to take: greedy, lazy greedy and baselines.

Section 4.3 of Taniguchi et al. turns active perception into the maximisation
of a submodular, non-decreasing set function (the information gain of the
modalities not yet observed).  This module keeps the *objective* -- the set
function, seen only through its marginal gains -- apart from the *optimizers*
that choose the actions, which are picked by name (``select(objective,
"lazy")``), in the spirit of the apricot library.

The objective protocol (``actions``, ``gain``, ``commit`` and the optional
members) and the objectives themselves are in :mod:`mhdp.objectives`.

Optimizers
----------
``"greedy"`` (Algorithm 1 of the paper), ``"lazy"`` (Algorithm 2, Minoux's
accelerated greedy) and ``"random"`` (a baseline), all in :data:`OPTIMIZERS`
and run through :func:`select`.  Both greedy optimizers become cost-aware
(cost-benefit greedy compared with the best single affordable action) when
``costs`` or ``time_budget`` is given.  :func:`brute_force` and
:func:`mean_over_orders` give the exhaustive baselines used for evaluation.

References
----------
G. L. Nemhauser, L. A. Wolsey and M. L. Fisher (1978), an analysis of
approximations for maximizing submodular set functions.
M. Minoux (1978), accelerated greedy algorithms for maximizing submodular set
functions.
S. Khuller, A. Moss and J. Naor (1999), the budgeted maximum coverage problem.
J. Leskovec et al. (2007), cost-effective outbreak detection in networks
(CELF).
"""

from __future__ import annotations

import copy as _copy
import heapq
import itertools
import math
import numbers
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Sequence

from ._validation import check_random_state, is_real
from .errors import InputError
from .objectives import check_action_names

__all__ = [
    "SelectionResult",
    "Decision",
    "Engine",
    "StopRule",
    "BruteForceResult",
    "greedy",
    "lazy",
    "random_selection",
    "select",
    "OPTIMIZERS",
    "brute_force",
    "all_orders",
    "mean_over_orders",
]

# Relative margin by which the best single action must beat the cost-benefit
# plan before it replaces it (so that exact ties keep the plan).
_SINGLE_MARGIN = 1e-12


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SelectionResult:
    """What an optimizer chose and what it cost to choose it.

    Attributes
    ----------
    sequence : list of str
        The committed actions, in order.
    gains : list of dict
        One dict per step, ``action -> gain`` for every value known at that
        step: values evaluated at the step and, for ``lazy``, stale values
        carried over as upper bounds.  For ``greedy`` it holds every
        remaining (affordable) action; for ``random`` it is empty.  If the
        gain stopping rule fired, a trailing entry holds the values of the
        step that was evaluated but not taken, so ``gains`` may be one longer
        than ``sequence``.
    chosen_gains : list of float
        The gain of each chosen action at its step; NaN when the action was
        taken without evaluation (``random``, and ``lazy``'s last action
        with ``evaluate_last=False``).
    n_evaluations : int
        Total number of calls to ``objective.gain`` (or ``gain_with_error``).
    evaluations_per_step : list of int
        Calls per step (same length as ``gains``); sums to ``n_evaluations``.
    stopped_by : {None, "budget", "time", "gain", "confidence", "exhausted"}
        Why selection ended: ``None`` when no budget was given and every
        action was taken; ``"budget"`` when ``budget`` steps were made;
        ``"exhausted"`` when actions ran out before ``budget`` was reached;
        ``"time"`` when no remaining action fits the time budget (or the
        best single action was preferred, see :func:`greedy`); ``"gain"``
        and ``"confidence"`` for the stopping rules.
    cost_spent : float
        Sum of the costs of the chosen actions (number of steps without costs).
    method : str
        Name of the optimizer.
    evaluated : list of tuple of str
        The actions evaluated at each step (same length as ``gains``).
    gain_errors : list of dict
        One dict per step, ``action -> standard error`` of the values
        evaluated at that step; empty dicts unless the objective has
        ``gain_with_error``.
    alternatives : dict
        Cost-aware mode only: ``{"cost_benefit": total, "best_single": gain}``,
        the total gain of the cost-benefit plan (predicted from the first
        step's gains for adaptive objectives) and the gain of the best single
        affordable action that it was compared with.  Empty otherwise.
    ties : dict
        Index into ``sequence`` -> the actions the objective could not tell
        apart at that step (optional objective member ``settle``, see
        :class:`mhdp.decision.AdaptiveMC`), among which its tie rule chose;
        only the steps where the tie rule fired.
    """

    sequence: list
    gains: list
    chosen_gains: list
    n_evaluations: int
    evaluations_per_step: list
    stopped_by: str | None
    cost_spent: float
    method: str = ""
    evaluated: list = field(default_factory=list)
    gain_errors: list = field(default_factory=list)
    alternatives: dict = field(default_factory=dict)
    ties: dict = field(default_factory=dict)

    @property
    def total_gain(self) -> float:
        """Sum of :attr:`chosen_gains` (NaN if one of them is unknown)."""
        return float(sum(self.chosen_gains))


@dataclass(frozen=True)
class BruteForceResult:
    """Exhaustive baseline over all subsets, one entry per size ``L = 0..max_size``.

    Attributes
    ----------
    best, worst, average : list of float
        Best, worst and mean score over all subsets of size ``L``.
    best_sets, worst_sets : list of frozenset
        A subset reaching ``best[L]`` / ``worst[L]`` (the first one in
        :func:`itertools.combinations` order of ``actions``).
    """

    best: list
    worst: list
    average: list
    best_sets: list
    worst_sets: list


@dataclass(frozen=True)
class StopRule:
    """When a step-by-step selection stops (:class:`Engine`, :class:`mhdp.session.Session`, :func:`mhdp.session.plan`,
    :func:`mhdp.protocol.evaluate`, the server and the Gymnasium environment): the first rule that fires.

    Parameters
    ----------
    gain : float, optional
        Stop, before committing, when the gain of the action that would be
        taken next is below this (nats).
    confidence : float, optional
        Stop before a step when the top category's probability exceeds this
        (the objective's ``confidence()``).
    budget : int, optional
        At most this many actions.
    time_budget : float, optional
        The total cost of the actions taken never exceeds this (with costs;
        without, every action costs 1).
    """

    gain: float | None = None
    confidence: float | None = None
    budget: int | None = None
    time_budget: float | None = None

    def __post_init__(self):
        if self.budget is not None and (not isinstance(self.budget, numbers.Integral) or isinstance(self.budget, bool)
                                        or self.budget < 0):
            raise InputError(f"the stop rule's budget must be a non-negative integer or None, got {self.budget!r}")
        if self.time_budget is not None and (not is_real(self.time_budget) or math.isnan(self.time_budget)
                                             or self.time_budget < 0):
            raise InputError(f"the stop rule's time_budget must be a non-negative number, got {self.time_budget!r}")
        for name in ("gain", "confidence"):
            v = getattr(self, name)
            if v is not None and (not is_real(v) or math.isnan(v)):
                raise InputError(f"the stop rule's {name} must be a number, got {v!r}")
        if self.confidence is not None and not 0.0 <= self.confidence <= 1.0:
            raise InputError(f"the stop rule's confidence is a probability in [0, 1], got {self.confidence!r}")

    def to_dict(self) -> dict:
        """The rule as plain data (JSON-ready)."""
        return {"gain": self.gain, "confidence": self.confidence, "budget": self.budget, "time_budget": self.time_budget}


# ---------------------------------------------------------------------------
# Validation of the options
# ---------------------------------------------------------------------------


@dataclass
class _Options:
    actions: tuple
    budget: int | None
    costs: dict | None
    time_budget: float
    stop_gain: float | None
    stop_confidence: float | None
    evaluate_last: bool

    @property
    def cost_mode(self) -> bool:
        return self.costs is not None


def _validate(objective, stop, costs, evaluate_last, use_gain: bool = True) -> _Options:
    """The options of a run: ``stop`` a :class:`StopRule` (None: none), ``costs`` action -> cost; ``use_gain``
    False for random selection, which evaluates no gain (its ``stop.gain`` is ignored)."""
    stop = StopRule() if stop is None else stop
    if not isinstance(stop, StopRule):
        raise InputError(f"stop must be a StopRule, got {type(stop).__name__}")
    budget, time_budget = stop.budget, stop.time_budget
    stop_gain = stop.gain if use_gain else None
    stop_confidence = stop.confidence
    for member in ("actions", "gain", "commit"):
        if not hasattr(objective, member):
            raise InputError(f"objective has no {member!r}; it must provide actions, gain() and commit()")
    actions = check_action_names(objective.actions)
    if budget is not None:
        if not isinstance(budget, numbers.Integral) or isinstance(budget, bool) or budget < 0:
            raise InputError(f"budget must be a non-negative integer or None, got {budget!r}")
        budget = int(budget)
    if time_budget is not None:
        if not is_real(time_budget) or math.isnan(time_budget) or time_budget < 0:
            raise InputError(f"time_budget must be a non-negative number, got {time_budget!r}")
        time_budget = float(time_budget)
    if costs is not None:
        if not isinstance(costs, dict):
            raise InputError("costs must be a dict: action -> cost")
        known = set(actions)
        unknown = [a for a in costs if a not in known]
        if unknown:
            raise InputError(f"costs given for unknown action(s) {unknown}")
        missing = [a for a in actions if a not in costs]
        if missing:
            raise InputError(f"costs missing for action(s) {missing}")
        for a, c in costs.items():
            if not is_real(c) or not math.isfinite(c) or c <= 0:
                raise InputError(f"cost of action {a!r} must be a finite number > 0, got {c!r}")
        costs = {a: float(costs[a]) for a in actions}
    elif time_budget is not None:
        costs = {a: 1.0 for a in actions}
    if costs is not None and time_budget is None:
        time_budget = math.inf
    if stop_gain is not None:
        stop_gain = float(stop_gain)
    if stop_confidence is not None:
        if not callable(getattr(objective, "confidence", None)):
            raise InputError("a stop rule's confidence needs an objective with a confidence() method")
        stop_confidence = float(stop_confidence)
    return _Options(actions, budget, costs, time_budget if time_budget is not None else math.inf,
                    stop_gain, stop_confidence, bool(evaluate_last))


# ---------------------------------------------------------------------------
# The greedy engine (plain and lazy, with or without costs)
# ---------------------------------------------------------------------------


class _Trace:
    """Mutable record of a run, frozen into a SelectionResult at the end."""

    def __init__(self, objective):
        self.objective = objective
        self._with_error = callable(getattr(objective, "gain_with_error", None))
        self.sequence: list = []
        self.gains: list = []
        self.chosen: list = []
        self.per_step: list = []
        self.evaluated: list = []
        self.errors: list = []
        self.spent = 0.0
        self.stopped_by = None
        self.alternatives: dict = {}
        self.ties: dict = {}
        self._step_evals: list = []
        self._step_errors: dict = {}

    def evaluate(self, action: str, against: float | None = None) -> float:
        """One gain evaluation. ``against`` is the value it will be compared with, if any: an
        objective with ``gain_with_error_vs(action, threshold)`` (adaptive Monte Carlo) may then
        stop refining the estimate as soon as the comparison is settled."""
        vs = getattr(self.objective, "gain_with_error_vs", None)
        if against is not None and callable(vs):
            value, err = vs(action, float(against))
            self._step_errors[action] = float(err)
        elif self._with_error:
            value, err = self.objective.gain_with_error(action)
            self._step_errors[action] = float(err)
        else:
            value = self.objective.gain(action)
        value = float(value)
        if not math.isfinite(value):
            raise InputError(f"objective returned a non-finite gain {value!r} for action {action!r}")
        self._step_evals.append(action)
        return value

    def end_step(self, known: dict) -> None:
        self.gains.append(known)
        self.per_step.append(len(self._step_evals))
        self.evaluated.append(tuple(self._step_evals))
        self.errors.append(self._step_errors)
        self._step_evals = []
        self._step_errors = {}

    def take(self, action: str, gain: float, cost: float) -> None:
        self.objective.commit(action)
        self.sequence.append(action)
        self.chosen.append(gain)
        self.spent += cost

    def result(self, method: str, cost_mode: bool) -> SelectionResult:
        return SelectionResult(
            sequence=list(self.sequence),
            gains=list(self.gains),
            chosen_gains=list(self.chosen),
            n_evaluations=int(sum(self.per_step)),
            evaluations_per_step=list(self.per_step),
            stopped_by=self.stopped_by,
            cost_spent=float(self.spent) if cost_mode else float(len(self.sequence)),
            method=method,
            evaluated=list(self.evaluated),
            gain_errors=list(self.errors),
            alternatives=dict(self.alternatives),
            ties=dict(self.ties),
        )


def _end_reason(opts: _Options, trace: _Trace, remaining: list) -> tuple[bool, list]:
    """Check the budget, exhaustion and time rules; return (stop, affordable)."""
    if opts.budget is not None and len(trace.sequence) >= opts.budget:
        trace.stopped_by = "budget"
        return True, remaining
    if not remaining:
        if len(trace.sequence) < len(opts.actions):  # the others were dropped as unaffordable
            trace.stopped_by = "time"
        else:
            trace.stopped_by = "exhausted" if opts.budget is not None else None
        return True, remaining
    if opts.cost_mode:
        remaining = [a for a in remaining if trace.spent + opts.costs[a] <= opts.time_budget]
        if not remaining:
            trace.stopped_by = "time"
            return True, remaining
    if opts.stop_confidence is not None:
        if float(trace.objective.confidence()) > opts.stop_confidence:
            trace.stopped_by = "confidence"
            return True, remaining
    return False, remaining


def _predicted_plan(opts: _Options, trace: _Trace, values: dict, remaining: list) -> float:
    """Total gain of the cost-benefit packing if the current gains never changed."""
    index = {a: i for i, a in enumerate(opts.actions)}
    order = sorted(remaining, key=lambda a: (-(values[a] / opts.costs[a]), index[a]))
    spent, steps, total = trace.spent, len(trace.sequence), 0.0
    for a in order:
        if opts.budget is not None and steps >= opts.budget:
            break
        if spent + opts.costs[a] > opts.time_budget:
            continue
        if opts.stop_gain is not None and values[a] < opts.stop_gain:
            break
        spent += opts.costs[a]
        steps += 1
        total += values[a]
    return total


def _best_single(opts: _Options, values: dict, candidates: Iterable[str]) -> str | None:
    best = None
    for a in candidates:  # candidates in action order: first wins ties
        if best is None or values[a] > values[best]:
            best = a
    return best


@dataclass(frozen=True)
class Decision:
    """One step's choice of the step-by-step engine (:class:`Engine`).

    Attributes
    ----------
    action : str
        The action the optimizer would take now.
    gain : float
        Its gain at this step (NaN when taken without evaluation).
    known : dict
        Action -> latest known gain of every remaining action (fresh or, for
        lazy greedy, a stale upper bound).
    errors : dict
        Action -> standard error of the values evaluated at this step.
    final : bool
        True when the optimizer stops after this action whatever happens (the
        best single affordable action preferred to a cost-benefit plan).
    tied : tuple of str
        Empty, or the actions whose gains the objective could not separate
        (see the optional objective member ``settle``): ``action`` was chosen
        among them by its tie rule.
    """

    action: str
    gain: float
    known: dict
    errors: dict
    final: bool = False
    tied: tuple = ()


def _steps(trace: "_Trace", opts: _Options, use_lazy: bool, single_check: bool):
    """Greedy or lazy greedy as a generator, maximising gain (or gain per cost in cost mode).

    Protocol (see :class:`Engine`, which drives it): the generator first yields
    ``None`` (ready). At a ``None`` it accepts ``send(action)`` -- an action
    taken outside the optimizer's choice, committed at once -- or
    ``send(None)``, which computes the next step and yields a
    :class:`Decision`. At a Decision it expects ``send(action_taken)`` (the
    decision's action, or any other remaining one), commits it and yields
    ``None`` again. It returns its :class:`_Trace` when selection ends.

    ``single_check`` (adaptive objectives in cost mode): at the first step,
    take the best single affordable action instead of the cost-benefit choice
    if its gain exceeds the predicted gain of the whole cost-benefit plan,
    and stop there.
    """
    actions = opts.actions
    index = {a: i for i, a in enumerate(actions)}
    costs = opts.costs

    def key(a: str, g: float) -> float:
        return g / costs[a] if costs is not None else g

    def cost(a: str) -> float:
        return costs[a] if costs is not None else 1.0

    remaining = list(actions)  # kept in action order
    bound: dict = {}  # latest known gain of each remaining action
    fresh: dict = {}  # step at which that gain was evaluated
    heap: list = []  # lazy: (-key, index, action)

    def take(a: str, chosen: str | None, gain: float) -> None:
        nonlocal remaining
        _check_can_take(trace, opts, a)
        if a != chosen and chosen is not None and use_lazy and chosen in bound:
            # the choice was not taken: it goes back among the candidates, with its fresh bound
            heapq.heappush(heap, (-key(chosen, bound[chosen]), index[chosen], chosen))
        trace.take(a, gain if a == chosen else bound.get(a, math.nan), cost(a))
        remaining = [b for b in remaining if b != a]
        bound.pop(a, None)

    def outside():
        """Accept actions taken outside a decision until asked for the next step."""
        x = yield None
        while x is not None:
            trace.end_step({})
            take(x, None, math.nan)
            x = yield None

    yield from outside()
    skip_last = use_lazy and not opts.evaluate_last and opts.stop_gain is None and not opts.cost_mode
    step = 0
    while True:
        stop, remaining = _end_reason(opts, trace, remaining)
        if stop:
            break
        step += 1
        alive = set(remaining)
        final = False
        tied: tuple = ()
        if skip_last and len(remaining) == 1:
            # Lazy greedy takes the last remaining action without evaluating
            # it: whatever its gain, it is the only choice left.
            a = remaining[0]
            trace.end_step({a: bound[a]} if a in bound else {})
            taken = yield Decision(a, math.nan, {a: bound[a]} if a in bound else {}, {})
            take(a if taken is None else taken, a, math.nan)
            yield from outside()
            continue
        if not use_lazy or step == 1:
            best_key = None
            for a in remaining:
                against = None if best_key is None else best_key * cost(a)
                bound[a] = trace.evaluate(a, against)
                fresh[a] = step
                if best_key is None or key(a, bound[a]) > best_key:
                    best_key = key(a, bound[a])
            chosen = None
            for a in remaining:
                if chosen is None or key(a, bound[a]) > key(chosen, bound[chosen]):
                    chosen = a
            settle = getattr(trace.objective, "settle", None)
            settled = settle(list(remaining), costs) if callable(settle) else None
            if settled is not None:  # near-ties refined by more draws; a remaining tie broken by rule
                chosen, tied = settled.action, tuple(settled.tied)
                for a in remaining:
                    bound[a] = float(settled.estimates[a].value)
                    trace._step_errors[a] = float(settled.estimates[a].stderr)
            if use_lazy:
                heap = [(-key(a, bound[a]), index[a], a) for a in remaining if a != chosen]
                heapq.heapify(heap)
        else:
            settle = getattr(trace.objective, "settle", None)
            while True:
                _, i, a = heapq.heappop(heap)
                if a not in alive:  # taken, or no longer affordable: dropped for good
                    continue
                if fresh[a] == step:
                    chosen = a
                    now = [b for b in remaining if fresh.get(b) == step]
                    settled = settle(now, None if costs is None else {b: costs[b] for b in now}) \
                        if callable(settle) and len(now) >= 2 else None
                    if settled is None:
                        break
                    # the actions evaluated at this step, refined; the stale bounds stay upper bounds
                    for b in now:
                        bound[b] = float(settled.estimates[b].value)
                        trace._step_errors[b] = float(settled.estimates[b].stderr)
                    stale = max((key(b, bound[b]) for b in remaining if fresh.get(b) != step), default=-math.inf)
                    if key(settled.best, bound[settled.best]) >= stale:
                        chosen, tied = settled.action, tuple(settled.tied)
                        heap = [(-key(b, bound[b]), index[b], b) for b in remaining if b != chosen]
                        heapq.heapify(heap)
                        break
                    # a stale bound is higher than the refined gains: evaluate it next (it tops the heap)
                    heap = [(-key(b, bound[b]), index[b], b) for b in remaining]
                    heapq.heapify(heap)
                    continue
                # the decision this evaluation feeds: does it beat the next best bound?
                against = -heap[0][0] * cost(a) if heap else None
                bound[a] = trace.evaluate(a, against)
                fresh[a] = step
                heapq.heappush(heap, (-key(a, bound[a]), i, a))
        known = {a: bound[a] for a in remaining}
        if single_check and step == 1:
            single = _best_single(opts, bound, remaining)
            plan = _predicted_plan(opts, trace, bound, remaining)
            trace.alternatives = {"cost_benefit": plan, "best_single": bound[single]}
            if bound[single] > plan + _SINGLE_MARGIN * max(1.0, abs(plan)):
                chosen = single  # (if its gain is below stop.gain, so is every other)
                tied = ()
                final = opts.stop_gain is None or bound[chosen] >= opts.stop_gain
        if not final and opts.stop_gain is not None and bound[chosen] < opts.stop_gain:
            trace.end_step(known)
            trace.stopped_by = "gain"
            break
        errors = dict(trace._step_errors)
        trace.end_step(known)
        if tied:
            trace.ties[len(trace.sequence)] = tied
        taken = yield Decision(chosen, bound[chosen], dict(known), errors, final, tied)
        take(chosen if taken is None else taken, chosen, bound[chosen])
        if final:
            trace.stopped_by = "time"
            yield None
            return trace
        yield from outside()
    return trace


def _check_can_take(trace: "_Trace", opts: _Options, a) -> None:
    if a not in opts.actions or a in trace.sequence:
        raise InputError(f"action {a!r} cannot be taken: the actions left are "
                         f"{[b for b in opts.actions if b not in trace.sequence]}")


def _random_steps(trace: "_Trace", opts: _Options, rng):
    """The random baseline with the protocol of :func:`_steps`: each step a uniform draw among the affordable actions."""
    remaining = list(opts.actions)

    def outside():
        nonlocal remaining
        x = yield None
        while x is not None:
            _check_can_take(trace, opts, x)
            trace.end_step({})
            trace.take(x, math.nan, opts.costs[x] if opts.cost_mode else 1.0)
            remaining = [b for b in remaining if b != x]
            x = yield None

    yield from outside()
    while True:
        stop, remaining = _end_reason(opts, trace, remaining)
        if stop:
            break
        a = remaining[int(rng.integers(len(remaining)))]
        trace.end_step({})
        taken = yield Decision(a, math.nan, {}, {})
        taken = a if taken is None else taken
        _check_can_take(trace, opts, taken)
        trace.take(taken, math.nan, opts.costs[taken] if opts.cost_mode else 1.0)
        remaining = [b for b in remaining if b != taken]
        yield from outside()
    return trace


def _drive(gen):
    """Run a step generator to the end, taking every decision; return its trace."""
    next(gen)
    try:
        while True:
            d = gen.send(None)
            gen.send(d.action)
            if d.final:
                gen.send(None)
    except StopIteration as stop:
        return stop.value


class Engine:
    """An optimizer run step by step, for a controller that owns its loop (ask / tell).

    ``greedy`` and ``lazy`` (with costs, time budget and stopping rules) are
    the same code whether they run to the end inside :func:`select` or one
    decision at a time here: :meth:`next_decision` computes the next choice
    (lazy greedy keeps its stale bounds between steps), :meth:`take` commits
    the action actually taken -- the suggestion or another remaining action --
    through ``objective.commit``.

    Parameters
    ----------
    objective : Objective
    method : {"greedy", "lazy", "random"}
    stop : StopRule, optional
        When to stop (default: when the actions run out).
    costs, random_state, evaluate_last
        As for :func:`greedy` and :func:`random_selection`. In cost mode (costs
        or ``stop.time_budget``) the objective is treated as adaptive (step by
        step; see :func:`greedy`).
    """

    def __init__(self, objective, method: str = "greedy", stop: StopRule | None = None, *, costs=None,
                 random_state=None, evaluate_last=False):
        if method not in OPTIMIZERS:
            raise InputError(f"unknown selection method {method!r}; choose one of {sorted(OPTIMIZERS)}")
        opts = _validate(objective, stop, costs, evaluate_last, use_gain=method != "random")
        self.method = method
        self._opts = opts
        self._cost_mode = opts.cost_mode
        self._run = _Trace(objective)
        if method == "random":
            self._gen = _random_steps(self._run, opts, check_random_state(random_state))
        else:
            self._gen = _steps(self._run, opts, use_lazy=method == "lazy", single_check=opts.cost_mode)
        next(self._gen)
        self._pending: Decision | None = None
        self._trace = None

    @property
    def done(self) -> bool:
        """True once the optimizer has stopped (see :attr:`stopped_by`)."""
        return self._trace is not None

    @property
    def stopped_by(self):
        """Why selection ended (as :attr:`SelectionResult.stopped_by`); None while it goes on."""
        return None if self._trace is None else self._trace.stopped_by

    def next_decision(self) -> Decision | None:
        """The next choice (computed once, then returned again until :meth:`take`); None when stopped."""
        if self._trace is None and self._pending is None:
            try:
                self._pending = self._gen.send(None)
            except StopIteration as stop:
                self._trace = stop.value
        return self._pending

    def take(self, action: str) -> None:
        """Commit ``action`` (the pending decision's or any remaining action)."""
        if self._trace is not None:
            raise InputError(f"selection has ended ({self.stopped_by}); no action is expected")
        _check_can_take(self._run, self._opts, action)  # before the generator: an error inside it would end it
        try:
            self._gen.send(action)
            if self._pending is not None and self._pending.final:
                self._gen.send(None)
        except StopIteration as stop:
            self._trace = stop.value
        self._pending = None

    def result(self) -> "SelectionResult":
        """The run so far as a :class:`SelectionResult`."""
        return self._run.result(self.method, self._cost_mode)


def _run(objective, opts: _Options, use_lazy: bool, single_check: bool) -> _Trace:
    """Greedy or lazy greedy to the end (:func:`_steps`, every decision taken)."""
    return _drive(_steps(_Trace(objective), opts, use_lazy, single_check))


def _cost_aware(objective, opts: _Options, use_lazy: bool, method: str) -> SelectionResult:
    """Cost-benefit greedy compared with the best single affordable action."""
    if getattr(objective, "adaptive", True):
        return _run(objective, opts, use_lazy, single_check=True).result(method, True)
    # Non-adaptive: plan on a copy, compare, then commit the winner.
    dry = objective.copy() if callable(getattr(objective, "copy", None)) else _copy.deepcopy(objective)
    plan = _run(dry, opts, use_lazy, single_check=False)
    total = float(sum(plan.chosen))
    single = None
    if plan.gains and plan.evaluated[0]:
        first = plan.gains[0]  # every affordable action, evaluated at step 1
        single = _best_single(opts, first, [a for a in opts.actions if a in first])
        if opts.stop_gain is not None and first[single] < opts.stop_gain:
            single = None
    if single is not None:
        plan.alternatives = {"cost_benefit": total, "best_single": plan.gains[0][single]}
    if single is not None and plan.gains[0][single] > total + _SINGLE_MARGIN * max(1.0, abs(total)):
        objective.commit(single)
        return SelectionResult(
            sequence=[single],
            gains=[plan.gains[0]],
            chosen_gains=[plan.gains[0][single]],
            n_evaluations=int(sum(plan.per_step)),
            evaluations_per_step=[int(sum(plan.per_step))],
            stopped_by="time",
            cost_spent=opts.costs[single],
            method=method,
            evaluated=[tuple(a for step in plan.evaluated for a in step)],
            gain_errors=[{k: v for step in plan.errors for k, v in step.items()}],
            alternatives=dict(plan.alternatives),
        )
    for a in plan.sequence:
        objective.commit(a)
    return plan.result(method, True)


# ---------------------------------------------------------------------------
# Public optimizers
# ---------------------------------------------------------------------------


_COMMON_PARAMETERS = """
    Parameters
    ----------
    objective : Objective
        The objective (see the module docstring); it is committed to in
        place.
    stop : StopRule, optional
        When to stop: ``budget`` (at most :math:`L` actions; default: all of
        them), ``time_budget`` (the sum of the costs of the chosen actions
        never exceeds it, compared exactly in floating point; without
        ``costs`` every action costs 1), ``gain`` (stop, before committing,
        when the fresh gain of the action that would be taken next is below
        it, in nats; for plain greedy and lazy the best available gain) and
        ``confidence`` (before each step, stop if ``objective.confidence()``
        exceeds it).
    costs : dict, optional
        ``action -> cost > 0`` (e.g. seconds) for every action.  Giving
        ``costs`` or ``stop.time_budget`` switches on the cost-aware mode.
    random_state : None, int or numpy.random.Generator, optional
        Used by ``random`` only.
    evaluate_last : bool, default False
        Used by ``lazy`` only; see :func:`lazy`.

    Returns
    -------
    SelectionResult
"""


def greedy(objective, stop: StopRule | None = None, *, costs=None, random_state=None,
           evaluate_last=False) -> SelectionResult:
    """Greedy selection (Algorithm 1 of the paper).

    Each step evaluates the gain of every remaining action and commits the
    best one (ties: the first in ``objective.actions``).  The last remaining
    action is evaluated too, so choosing all 19 of 19 candidates costs
    19 + 18 + ... + 1 = 190 evaluations, the count given in the paper.

    In the cost-aware mode the rule is the cost-benefit one: the best gain
    per cost among the actions that still fit in the remaining time budget.
    That plan is compared with the best single affordable action, and the
    better of the two is returned, which for a monotone submodular
    non-adaptive objective keeps the :math:`(1 - 1/e)/2` guarantee
    (Khuller et al. 1999; Leskovec et al. 2007):

    * non-adaptive objectives (``adaptive = False``) are planned on a copy
      (``objective.copy()`` or ``copy.deepcopy``); the total gain of the
      plan is compared with the gain of the best single affordable action
      (from the plan's first step), and the winner is committed to
      ``objective``.  Choosing the single action sets ``stopped_by="time"``
      and charges all the evaluations to its one step.
    * adaptive objectives cannot be planned ahead, so the run is step by
      step on the objective itself: at the first step, after evaluating
      every affordable action, the best single action is taken instead of the
      cost-benefit choice, and selection stops (``stopped_by="time"``), if
      its gain exceeds the *predicted* gain of the whole plan -- the total
      first-step gain of the actions that cost-benefit greedy would pack if
      no gain ever changed.  The prediction ignores diminishing returns and is
      therefore optimistic: the single action is preferred only when it is
      clearly better.  Otherwise cost-benefit greedy goes on step by step.

    With all costs equal to 1 and ``StopRule(time_budget=L)`` the result is the same
    as plain greedy with ``budget=L`` for a monotone objective.
    """
    opts = _validate(objective, stop, costs, evaluate_last)
    if opts.cost_mode:
        return _cost_aware(objective, opts, use_lazy=False, method="greedy")
    return _run(objective, opts, use_lazy=False, single_check=False).result("greedy", False)


def lazy(objective, stop: StopRule | None = None, *, costs=None, random_state=None,
         evaluate_last=False) -> SelectionResult:
    """Lazy greedy selection (Algorithm 2 of the paper; Minoux 1978).

    The first step evaluates every action.  Afterwards the last known gains
    are kept in a priority queue as upper bounds (valid for a submodular
    objective): the top entry is popped; if it was evaluated in the current
    step it is committed, otherwise it is re-evaluated, pushed back, and the
    loop goes on.  Unlike the printed Algorithm 2, an entry refreshed in the
    current step is never re-evaluated.  Ties are broken by action order, so
    for an (exactly) submodular objective the sequence is the one of
    :func:`greedy`.  For Monte Carlo gains the stale values are only
    approximately upper bounds, and the sequence may differ from greedy's
    where gains are within the Monte Carlo error.

    When exactly one action remains and ``evaluate_last`` is False, it is
    taken without being evaluated (its entry in ``chosen_gains`` is NaN);
    this is not done when ``stop.gain`` is set or in the cost-aware
    mode, which need its gain.  So for 19 candidates taken to the end lazy
    spends one evaluation less than with ``evaluate_last=True``, the setting
    that counts like greedy's 190 (which evaluates the last step too).

    In the cost-aware mode the queue is ordered by gain per cost (CELF) and
    actions that no longer fit in the time budget are dropped; the plan is
    compared with the best single action as described in :func:`greedy`.
    """
    opts = _validate(objective, stop, costs, evaluate_last)
    if opts.cost_mode:
        return _cost_aware(objective, opts, use_lazy=True, method="lazy")
    return _run(objective, opts, use_lazy=True, single_check=False).result("lazy", False)


def random_selection(objective, stop: StopRule | None = None, *, costs=None, random_state=None,
                     evaluate_last=False) -> SelectionResult:
    """Uniformly random order of the actions (baseline), without any evaluation.

    Each step commits an action drawn uniformly from the remaining ones that
    fit in the time budget, until ``budget``, the time budget or the actions
    run out.  ``stop.confidence`` is honoured; ``stop.gain`` is
    ignored (no gain is evaluated).  ``chosen_gains`` are NaN and
    ``n_evaluations`` is 0.
    """
    opts = _validate(objective, stop, costs, evaluate_last, use_gain=False)
    trace = _drive(_random_steps(_Trace(objective), opts, check_random_state(random_state)))
    return trace.result("random", opts.cost_mode)


for _f in (greedy, lazy, random_selection):
    if _f.__doc__:  # (None under python -OO)
        _f.__doc__ += _COMMON_PARAMETERS

#: Optimizers by name, for :func:`select`.
OPTIMIZERS: dict = {"greedy": greedy, "lazy": lazy, "random": random_selection}


def select(objective, method: str, stop: StopRule | None = None, *, costs=None, random_state=None,
           evaluate_last=False) -> SelectionResult:
    """Choose actions for ``objective`` with the optimizer named ``method``.

    Parameters
    ----------
    objective : Objective
        The objective; it is committed to in place.
    method : str
        A key of :data:`OPTIMIZERS`: ``"greedy"``, ``"lazy"`` or ``"random"``.
    stop, costs, random_state, evaluate_last
        See :func:`greedy` and :func:`lazy`.

    Returns
    -------
    SelectionResult

    Raises
    ------
    InputError
        For an unknown method or invalid options.
    """
    try:
        optimizer = OPTIMIZERS[method]
    except (KeyError, TypeError):
        raise InputError(f"unknown selection method {method!r}; choose one of {sorted(OPTIMIZERS)}") from None
    return optimizer(objective, stop, costs=costs, random_state=random_state,
                     evaluate_last=evaluate_last)


# ---------------------------------------------------------------------------
# Exhaustive baselines
# ---------------------------------------------------------------------------


def _max_size(actions: tuple, max_size) -> int:
    if max_size is None:
        return len(actions)
    if not isinstance(max_size, numbers.Integral) or isinstance(max_size, bool) or max_size < 0:
        raise InputError(f"max_size must be a non-negative integer or None, got {max_size!r}")
    return min(int(max_size), len(actions))


def brute_force(score: Callable[[frozenset], float], actions: Sequence[str], max_size: int | None = None,
                *, lower_is_better: bool = True) -> BruteForceResult:
    """Score every subset of ``actions`` of each size ``L = 0..max_size``.

    Parameters
    ----------
    score : callable
        ``score(frozenset_of_actions) -> float``, e.g. the KL divergence from
        the posterior given all modalities (lower is better).
    actions : sequence of str
        The candidate actions.
    max_size : int, optional
        Largest subset size (default: all actions).  The cost is the number
        of subsets, :math:`\\sum_L \\binom{n}{L}`.
    lower_is_better : bool, default True
        ``best`` is the minimum score; set False for a score to maximise
        (then ``best`` is the maximum and ``worst`` the minimum).

    Returns
    -------
    BruteForceResult
        ``best[L]``, ``worst[L]``, ``average[L]`` and the reaching subsets.
    """
    actions = check_action_names(actions)
    top = _max_size(actions, max_size)
    sign = 1.0 if lower_is_better else -1.0
    best, worst, average, best_sets, worst_sets = [], [], [], [], []
    for size in range(top + 1):
        lo = hi = None
        lo_set = hi_set = None
        total, count = 0.0, 0
        for combo in itertools.combinations(actions, size):
            subset = frozenset(combo)
            value = float(score(subset))
            total += value
            count += 1
            if lo is None or sign * value < sign * lo:
                lo, lo_set = value, subset
            if hi is None or sign * value > sign * hi:
                hi, hi_set = value, subset
        best.append(lo)
        worst.append(hi)
        average.append(total / count)
        best_sets.append(lo_set)
        worst_sets.append(hi_set)
    return BruteForceResult(best=best, worst=worst, average=average, best_sets=best_sets, worst_sets=worst_sets)


def all_orders(actions: Sequence[str]) -> Iterator[tuple[str, ...]]:
    """Iterate over every order (permutation) of ``actions``."""
    return itertools.permutations(check_action_names(actions))


def mean_over_orders(score: Callable[[frozenset], float], actions: Sequence[str],
                     max_size: int | None = None) -> list[float]:
    """Mean of ``score`` over the length-``L`` prefixes of every order of ``actions``.

    This is the "average over all orders" baseline.  Every subset of size
    ``L`` is the prefix of the same number of orders, ``L! (n-L)!``, so the
    result equals :attr:`BruteForceResult.average`, which is far cheaper
    (:math:`2^n` subsets against :math:`n!` orders); this function is the
    literal definition, for small ``n`` and for checking.

    Returns
    -------
    list of float
        One mean per ``L = 0..max_size``.
    """
    actions = check_action_names(actions)
    top = _max_size(actions, max_size)
    cache: dict = {}
    sums = [0.0] * (top + 1)
    n_orders = 0
    for order in all_orders(actions):
        n_orders += 1
        for size in range(top + 1):
            subset = frozenset(order[:size])
            if subset not in cache:
                cache[subset] = float(score(subset))
            sums[size] += cache[subset]
    return [s / n_orders for s in sums]
