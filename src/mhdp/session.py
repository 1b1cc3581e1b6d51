"""The robot's loop: an ask/tell session of active perception on one object.

A controller owns its loop; the library fits into it::

    s = Session(model, {"v": counts_v}, method="lazy", random_state=0)
    while True:
        sug = s.suggest()                 # the next action by information gain
        if sug.action is None:            # a stopping rule fired, or nothing is left
            break
        counts = robot.do(sug.action)     # {modality: histogram} the action yields
        s.observe(sug.action, counts)
    s.posterior, s.category               # the belief, last entry = a not-yet-seen category

Each observation is validated and resampled once, when it arrives; the
recognition of every observed set is kept, so :meth:`Session.suggest` reuses
it. The optimizer is the library's own (:class:`mhdp.selection.Engine`: greedy,
lazy greedy with its stale bounds kept between steps, or random), so a session
fed the same observations with the same seed makes the same choices as the
simulated protocol (:func:`mhdp.protocol.evaluate`, whose adaptive runs *are*
sessions). Costs, time budgets, stopping rules, actions yielding several
modalities and adaptive Monte Carlo all work as there.

A session on a sequence of fitted models (:func:`mhdp.ensemble.fit_ensemble`)
ranks actions by the information gain averaged over them, so that decisions
do not hang on one state of the training chain (:mod:`mhdp.ensemble`)::

    models = fit_ensemble(train, 4, random_state=0)
    s = Session(models, {"v": counts_v}, random_state=0)

Separate sessions may run in separate threads on one model: the compiled
parallel kernels are entered one call at a time (a lock in
:mod:`mhdp.active`), so threads interleave between kernel calls.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from typing import Mapping

import numpy as np

from ._validation import check_int, check_random_state, check_real, is_int, remaining_actions, spawn_seed
from . import selection as _sel
from .active import ActivePerception, RecognitionSettings, as_perceiver, object_seed
from .decision import DECISION_MC, AdaptiveMC
from .ensemble import ensemble_seeds
from .errors import InputError
from .infogain import IGEstimate
from .labels import label_table, mean_label_posterior
from .objectives import AdaptiveObjective, PlanObjective
from .selection import Engine, StopRule

__all__ = ["Session", "Suggestion", "STOP_REASONS", "plan", "MAX_WORK", "session_work", "check_work", "check_counts",
           "check_stop"]

#: What :attr:`Suggestion.reason` may say when the session should stop.
STOP_REASONS = ("stop_gain", "stop_confidence", "budget", "no_actions")

_REASON = {"gain": "stop_gain", "confidence": "stop_confidence", "budget": "budget", "time": "budget",
           "exhausted": "no_actions", None: "no_actions"}
_SESSION_FORMAT = 2

#: The most Gibbs sweeps one decision of a session may ask for, when its settings come from outside (a saved
#: state, :meth:`Session.from_json`; a request of :mod:`mhdp.serve`): :func:`session_work`. The defaults cost
#: 86,400 (5,000 samples + 4 chains x 100 burn-in sweeps, up to 16 recognitions of a near-tie).
MAX_WORK = 20_000_000
#: Largest seed of a saved state or a request (seeds are 63-bit, :func:`mhdp._validation.spawn_seed`).
MAX_SEED = 2**63 - 1
#: Largest stop budget (actions) of a saved state or a request.
MAX_BUDGET = 1_000_000
_INT64_MAX = 2**63 - 1
_METHODS = ("greedy", "lazy", "random")
_COMBINES = ("joint", "sum", "max")
_STOP_KEYS = ("gain", "confidence", "budget", "time_budget")  # the fields of mhdp.selection.StopRule
_STATE_KEYS = ("format", "format_version", "model", "seed", "params", "log")
_PARAM_KEYS = ("method", "actions", "costs", "stop", "combine", "settings", "mc")
_SETTING_KEYS = tuple(f.name for f in dataclasses.fields(RecognitionSettings))
_MC_KEYS = tuple(f.name for f in dataclasses.fields(AdaptiveMC))


def _short(x, n: int = 60) -> str:
    """repr of an outside value cut to about ``n`` characters, for messages (never an echo of a huge input)."""
    if is_int(x) and abs(x) >= 10**40:
        return f"an integer of {len(str(abs(x)))} digits"
    r = repr(x)
    return r if len(r) <= n else r[:n] + f"... ({len(r):,} characters)"


def session_work(perceiver, mc) -> int:
    """The Gibbs sweeps one decision of a session may cost: models x recognition draws x sweeps per recognition.

    A recognition runs ``n_resamples x chains`` chains of ``burn_in`` sweeps, then ``n_samples`` sweeps in all
    (chains: the largest divisor of ``n_samples / n_resamples`` up to ``n_chains``); a decision of adaptive Monte
    Carlo draws up to ``mc.max_draws`` recognitions (1 with ``mc=None``), each for every model of an ensemble.
    """
    st = perceiver.settings
    chains = math.gcd(st.n_samples // st.n_resamples, st.n_chains)
    sweeps = st.n_resamples * chains * st.burn_in + st.n_samples
    draws = 1 if mc is None else int(mc.max_draws)
    return perceiver.n_models * draws * sweeps


def check_work(perceiver, mc, max_work: int | None = MAX_WORK, where: str = "session") -> None:
    """Refuse, before any recognition runs, a session whose decisions could cost more than ``max_work`` sweeps.

    One request to :mod:`mhdp.serve` (or one saved state) must not stall every other session: a burn-in of
    10^12 would never end. ``max_work=None`` lifts the limit.
    """
    if max_work is None:
        return
    work = session_work(perceiver, mc)
    if work > max_work:
        st = perceiver.settings
        raise InputError(f"{where}: one decision could take {work:,} Gibbs sweeps ({perceiver.n_models} model(s) x "
                         f"{1 if mc is None else mc.max_draws} draw(s) x (n_samples {st.n_samples} + burn_in "
                         f"{st.burn_in} per chain, n_chains {st.n_chains}, n_resamples {st.n_resamples})); the limit "
                         f"is {max_work:,}: lower n_samples, burn_in or n_chains")


def check_counts(obj, what: str) -> dict:
    """JSON counts ``{modality: [int, ...]}`` as int64 arrays: non-negative integers whose sum fits int64.

    The shared check of a request's counts (:mod:`mhdp.serve`) and a saved state's (the session checks the
    modalities and their bins).
    """
    if not isinstance(obj, Mapping):
        raise InputError(f"{what} must be an object mapping modality names to lists of counts")
    out = {}
    for m, v in obj.items():
        if not isinstance(m, str):
            raise InputError(f"{what}: modality names must be strings, got {_short(m)}")
        if not isinstance(v, list) or not all(is_int(c) for c in v):
            raise InputError(f"{what}: modality {_short(m)} must be a list of integer counts")
        if any(c < 0 for c in v):
            raise InputError(f"{what}: modality {_short(m)} has a negative count")
        if sum(v) > _INT64_MAX:
            raise InputError(f"{what}: modality {_short(m)}: the counts add up to more than {_INT64_MAX} (int64)")
        out[m] = np.asarray(v, dtype=np.int64)
    return out


def check_stop(value, where: str, complete: bool = False) -> StopRule:
    """A stop rule from JSON (``{"gain", "confidence", "budget", "time_budget"}``, each null or a number) with every
    bound: gain finite, confidence in [0, 1], budget an integer in [0, MAX_BUDGET], time_budget finite and >= 0.
    ``complete``: every key must be there (a saved state)."""
    if not isinstance(value, Mapping):
        raise InputError(f"{where} must be an object with the keys {', '.join(_STOP_KEYS)}")
    extra = sorted(map(str, set(value) - set(_STOP_KEYS)))
    if extra:
        raise InputError(f"{where}: unknown keys {_short(extra)}; allowed: {list(_STOP_KEYS)}")
    missing = [k for k in _STOP_KEYS if k not in value] if complete else []
    if missing:
        raise InputError(f"{where}: missing key {missing[0]!r}")
    rule = {}
    for k, v in value.items():
        if v is None:
            rule[k] = None
        elif k == "budget":
            rule[k] = check_int(f"{where}.budget", v, minimum=0, maximum=MAX_BUDGET)
        elif k == "confidence":
            rule[k] = check_real(f"{where}.confidence", v, minimum=0.0, maximum=1.0)
        elif k == "time_budget":
            rule[k] = check_real(f"{where}.time_budget", v, minimum=0.0)
        else:
            rule[k] = check_real(f"{where}.{k}", v)
    return StopRule(**rule)


def _exact_keys(d, keys, where):
    if not isinstance(d, dict):
        raise InputError(f"{where} must be an object with the keys {', '.join(keys)}")
    extra = sorted(map(str, set(d) - set(keys)))
    if extra:
        raise InputError(f"{where}: unknown keys {_short(extra)}; allowed: {list(keys)}")
    missing = [k for k in keys if k not in d]
    if missing:
        raise InputError(f"{where}: missing key {missing[0]!r}")


def _state_settings(d) -> RecognitionSettings:
    _exact_keys(d, _SETTING_KEYS, "settings")
    for k in ("n_samples", "n_chains", "burn_in", "n_resamples"):
        check_int(f"settings.{k}", d[k], minimum=0)
    if not isinstance(d["calibrate"], bool):
        raise InputError(f"settings.calibrate must be true or false, got {d['calibrate']!r}")
    if not isinstance(d["target"], str):
        raise InputError(f"settings.target must be a string, got {d['target']!r}")
    return RecognitionSettings(**d)  # its own bounds


def _state_mc(d) -> AdaptiveMC | None:
    if d is None:
        return None
    _exact_keys(d, _MC_KEYS, "mc")
    for k in ("target_se", "z", "z_stop", "indifference"):
        check_real(f"mc.{k}", d[k])
    if d["k_min"] is not None:
        check_int("mc.k_min", d["k_min"], minimum=2)
    check_int("mc.max_draws", d["max_draws"], minimum=1)
    if not isinstance(d["break_ties"], bool):
        raise InputError(f"mc.break_ties must be true or false, got {d['break_ties']!r}")
    return AdaptiveMC(**d)  # its own bounds


def _state_params(params) -> dict:
    _exact_keys(params, _PARAM_KEYS, "params")
    if params["method"] not in _METHODS:
        raise InputError(f"params.method must be one of {', '.join(_METHODS)}, got {params['method']!r}")
    if params["combine"] not in _COMBINES:
        raise InputError(f"params.combine must be one of {', '.join(_COMBINES)}, got {params['combine']!r}")
    actions = params["actions"]
    if not isinstance(actions, dict) or not actions or not all(
            isinstance(v, list) and v and all(isinstance(m, str) for m in v) for v in actions.values()):
        raise InputError("params.actions must map action names to non-empty lists of modality names")
    costs = params["costs"]
    if costs is not None:
        if not isinstance(costs, dict):
            raise InputError("params.costs must be null or map action names to numbers")
        costs = {a: check_real(f"params.costs[{a!r}]", c) for a, c in costs.items()}
    return {"method": params["method"], "combine": params["combine"], "actions": actions, "costs": costs,
            "stop": check_stop(params["stop"], "params.stop", complete=True),
            "settings": _state_settings(params["settings"]), "mc": _state_mc(params["mc"])}


def _state_log(log, n_actions) -> list:
    # at most: the initial observation, then a suggestion and an observation per action, and a last suggestion
    if not isinstance(log, list) or not log:
        raise InputError("log must be a non-empty list")
    if len(log) > 2 * n_actions + 2:
        raise InputError(f"log has {len(log)} entries; a session on {n_actions} actions writes at most {2 * n_actions + 2}")
    out = []
    for i, e in enumerate(log):
        where = f"log[{i}]"
        if not isinstance(e, list) or not e or e[0] not in ("observe", "suggest"):
            raise InputError(f"{where} must be [\"suggest\"] or [\"observe\", action, counts]")
        if e[0] == "suggest":
            if len(e) != 1:
                raise InputError(f"{where}: a suggest entry is [\"suggest\"]")
            if i == 0:
                raise InputError("log[0] must be the initial observation")
            out.append(("suggest",))
            continue
        if len(e) != 3:
            raise InputError(f"{where}: an observe entry is [\"observe\", action, counts]")
        action, counts = e[1], e[2]
        if i == 0:
            if action is not None or counts is None:
                raise InputError("log[0] must be the initial observation [\"observe\", null, counts]")
        elif not isinstance(action, str):
            raise InputError(f"{where}: the action must be a string, got {_short(action)}")
        out.append(("observe", action, None if counts is None else check_counts(counts, f"{where} counts")))
    return out


def _parse_state(text):
    """A saved session's JSON text, every key, type and bound checked (InputError naming the part at fault)."""
    if not isinstance(text, str):
        raise InputError(f"a session state is JSON text, got {type(text).__name__}")
    try:
        doc = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, too many digits, too deep
        raise InputError(f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != "mhdp-session":
        raise InputError("not a session (no \"format\": \"mhdp-session\")")
    if doc.get("format_version") != _SESSION_FORMAT:
        raise InputError(f"session format {doc.get('format_version')!r} is not supported (this version reads {_SESSION_FORMAT})")
    _exact_keys(doc, _STATE_KEYS, "the state")
    if not isinstance(doc["model"], str):
        raise InputError(f"model must be the model's fingerprint (a string), got {doc['model']!r}")
    seed = check_int("seed", doc["seed"], minimum=0, maximum=MAX_SEED)
    params = _state_params(doc["params"])
    log = _state_log(doc["log"], len(params["actions"]))
    return doc["model"], seed, params, log


def _no_constant(name):
    raise ValueError(f"{name} is not a number in strict JSON")


@dataclasses.dataclass(frozen=True)
class Suggestion:
    """The next action a :class:`Session` suggests.

    Attributes
    ----------
    action : str or None
        The action to take next, or None when the session should stop.
    gain : float or None
        Its information gain (nats) at this step; None when not evaluated
        (``method="random"``, lazy greedy's last action, or a stop).
    stderr : float or None
        The standard error of ``gain``.
    gains : dict
        Action -> :class:`~mhdp.infogain.IGEstimate`, the latest estimate of
        every remaining action known at this step (for lazy greedy, actions not
        re-evaluated at this step carry their earlier estimate, an upper bound).
    reason : str or None
        None, or why the session should stop: ``"stop_gain"`` (the best
        remaining gain is below ``stop.gain``), ``"stop_confidence"`` (the top
        category passed ``stop.confidence``), ``"budget"`` (``stop.budget``
        actions or ``stop.time_budget`` is used up) or ``"no_actions"``.
    tied : tuple of str
        Empty, or the actions whose gains could not be told apart within
        ``mc.z`` standard errors even after ``mc.max_draws`` recognitions:
        ``action`` is the tie rule's choice among them (the cheapest, then the
        first in the action order; see :class:`mhdp.decision.AdaptiveMC`).
    """

    action: str | None
    gain: float | None
    stderr: float | None
    gains: dict
    reason: str | None = None
    tied: tuple = ()

    def to_dict(self) -> dict:
        """JSON-ready (no NaN: None where there is no value)."""
        return {"action": self.action, "gain": self.gain, "stderr": self.stderr, "reason": self.reason,
                "tied": list(self.tied),
                "gains": {a: {"value": e.value, "stderr": e.stderr} for a, e in self.gains.items()}}


def _finite_or_none(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _same_counts(a, b) -> bool:
    try:
        a = np.asarray(a)
    except (TypeError, ValueError, OverflowError):
        return False
    return a.shape == b.shape and bool(np.array_equal(a, b))


class Session:
    """Active perception of one object, step by step, driven by the caller (ask / tell).

    Parameters
    ----------
    perceiver : ActivePerception, MHDP or sequence of MHDP
        The perceiver (:class:`mhdp.active.ActivePerception`), or a fitted
        model, or an ensemble -- several models fitted independently on the
        same data (:func:`mhdp.ensemble.fit_ensemble`) -- from which one is
        built with ``actions`` and ``settings`` (:func:`mhdp.active.as_perceiver`).
        An ensemble ranks actions by the information gain averaged over its
        models, IG_bar(a) = mean_c IG_c(a), with standard error
        sqrt(sum_c se_c^2) / C (adaptive refinement and the tie rule apply to
        the averaged gains: :meth:`mhdp.active.ActivePerception.decide`). Model
        ``c`` recognises the object with its own seed (:attr:`seeds`; the
        first is the session's), so its gains are those of
        ``Session(models[c], ..., random_state=seeds[c])``. Categories are not
        aligned across models: :attr:`posterior`, :attr:`category` and
        :attr:`recognition` are the first model's, :attr:`posteriors` every
        model's, and ``stop.confidence`` compares the mean over the models of
        their top category's probability. An ensemble of one model is that
        model (the same session bit for bit).
    observed : mapping
        Modality -> (d_m,) counts observed before the session starts; ``{}``
        when nothing is observed yet: the first action is then chosen from the
        prior of a new object's category (:meth:`mhdp.model.MHDP.recognize`).
    method : {"greedy", "lazy", "random"}, default="greedy"
    actions : dict, optional
        Action name -> modalities it yields (default: the model's actions,
        else one per modality).
    costs : dict, optional
        Action -> cost (e.g. seconds); cost-benefit selection (see
        :func:`mhdp.selection.greedy`).
    stop : StopRule, optional
        When the session should stop (:class:`mhdp.selection.StopRule`:
        ``gain`` -- the best remaining information gain is below it (nats),
        ``confidence`` -- the top category's probability exceeds it,
        ``budget`` -- actions, ``time_budget`` -- total cost); default: when
        the actions run out.
    settings : RecognitionSettings, optional
        How the object is recognised (:class:`mhdp.active.RecognitionSettings`;
        default: the perceiver's, else ``RecognitionSettings()``).
    mc : AdaptiveMC or None, default=DECISION_MC
        Adaptive Monte Carlo (:class:`mhdp.decision.AdaptiveMC`). The default,
        :data:`mhdp.decision.DECISION_MC`, evaluates every gain on all K
        samples and, when the best two actions of a step (for lazy greedy:
        of those evaluated at the step) are not 2 standard errors apart (3
        before the cap), draws up to 16
        recognitions for the actions in contention, then breaks a remaining
        statistical tie by cost, then action order (:attr:`Suggestion.tied`).
        None: one recognition per step, the highest estimate wins.
    combine : {"joint", "sum", "max"}, default="joint"
        The value of an action yielding several modalities.
    random_state : None, int or numpy.random.Generator, default=0
        An int is the session's seed (:attr:`seed`); a Generator or None
        draws one.
    cache : RecognitionCache or sequence of RecognitionCache, optional
        Share an object's recognitions with other sessions (the simulated
        protocol does); ``observed`` then names modalities the cache holds.
        An ensemble takes one cache per model (``cache[c].ap.model`` is
        ``models[c]``), each seeded ``seeds[c]`` to recognise as the session
        would on its own.

    Attributes
    ----------
    model : MHDP
        The (first) model.
    models : tuple of MHDP
        Every model of the session (one unless it is an ensemble).
    seed : int
    seeds : tuple of int
        The recognition seed of each model (:func:`mhdp.ensemble.ensemble_seeds`
        of :attr:`seed`; the first is :attr:`seed`).
    """

    def __init__(self, perceiver, observed: Mapping, *, method: str = "greedy", actions=None, costs=None,
                 stop: StopRule | None = None, settings: RecognitionSettings | None = None,
                 mc: AdaptiveMC | None = DECISION_MC, combine: str = "joint", random_state=0, cache=None):
        seed = self.seed = object_seed(random_state)
        ap = as_perceiver(perceiver, actions, settings)
        self._ap = ap
        self.models = ap.models
        self.model = ap.model
        self.seeds = tuple(ensemble_seeds(ap.n_models, seed))
        stop = StopRule() if stop is None else stop
        if not isinstance(stop, StopRule):
            raise InputError(f"stop must be a StopRule, got {type(stop).__name__}")
        self.stop = stop
        self._params = {"method": method, "actions": {a: list(v) for a, v in ap.actions.items()}, "costs": costs,
                        "stop": stop.to_dict(), "combine": combine, "settings": ap.settings.to_dict(),
                        "mc": None if mc is None else dataclasses.asdict(mc)}
        self._log: list = []  # what happened, for to_json: ["observe", action|None, counts] and ["suggest"]
        if cache is None:
            caches = ap.caches(seed)
            if not isinstance(observed, Mapping):
                raise InputError("observed must map modality names to count vectors")
            added = {}
            for c in caches:
                added = c.add(observed)
            # nothing observed ({}): the first action is chosen from the prior (MHDP.recognize of nothing)
            self._log.append(["observe", None, {m: np.asarray(c).tolist() for m, c in observed.items()}])
            self._given = {m: np.asarray(observed[m]) for m in added}  # the counts as given, modality by modality
            initial = list(added)
        else:
            caches = ap.check_caches(cache)
            initial = list(observed)
            self._given = {}
        self._cache = caches[0]
        self._label_tables = None
        self._pending_obs: Mapping | None = None
        self._objective = AdaptiveObjective(ap, initial, self._reveal, random_state=[np.random.default_rng([s, 17]) for s in self.seeds],
                                            mc=mc, combine=combine, cache=caches)
        costs_in = None if costs is None else {a: costs[a] for a in self._objective.actions if a in costs}
        if costs is not None:
            unknown = [a for a in costs if a not in ap.actions]
            if unknown:
                raise InputError(f"costs name unknown action {unknown[0]!r}; the actions are {list(ap.actions)}")
        self._engine = Engine(self._objective, method, stop, costs=costs_in, random_state=np.random.default_rng([seed, 29]))
        self.history: list = []
        self.spent = 0.0
        self._costs = costs_in

    @property
    def perceiver(self):
        """The session's :class:`mhdp.active.ActivePerception`."""
        return self._ap

    # ------------------------------------------------------------------ state
    @property
    def actions(self) -> dict:
        """Action name -> the modalities it yields."""
        return dict(self._ap.actions)

    @property
    def observed_modalities(self) -> tuple:
        """The modalities observed so far, in model order."""
        return tuple(m for m in self.model.modalities_ if m in self._objective.modalities)

    @property
    def remaining(self) -> list:
        """Actions not yet taken that yield an unobserved modality."""
        return [a for a in self._objective.actions if a not in self.history
                and not set(self._ap.actions[a]) <= set(self._objective.modalities)]

    @property
    def recognition(self):
        """The current :class:`~mhdp.model.Recognition` (posterior samples)."""
        return self._objective.recognition

    @property
    def posterior(self) -> np.ndarray:
        """P(k | everything observed), (C+1,); the last entry is a not-yet-seen category."""
        return self.recognition.posterior.copy()

    @property
    def posteriors(self) -> list:
        """Every model's P(k | everything observed) (one array per model; categories not aligned across models)."""
        return [r.posterior.copy() for r in self._objective.recognitions]

    @property
    def category(self) -> int:
        """The most probable category (``C`` = not yet seen)."""
        return int(np.argmax(self.recognition.posterior))

    @property
    def label_posterior(self) -> dict:
        """Label -> P(label | everything observed), ``sum_k P(k | X) P(label | k)`` (:func:`mhdp.labels.label_table`).

        Needs the model's training labels. An ensemble averages its models' label posteriors: labels, unlike
        categories, are shared by the models.
        """
        if self._label_tables is None:
            self._label_tables = [m.label_table or label_table(m.model) for m in self._ap.members]
        mean = mean_label_posterior(self._label_tables, self._objective.recognitions)
        return {int(v): float(p) for v, p in zip(self._label_tables[0].labels, mean)}

    @property
    def n_evaluations(self) -> int:
        """IG evaluations made so far."""
        return self._engine.result().n_evaluations

    def result(self):
        """The optimizer's record so far (:class:`mhdp.selection.SelectionResult`)."""
        return self._engine.result()

    # --------------------------------------------------------------- ask/tell
    def suggest(self) -> Suggestion:
        """The next action, or ``action=None`` with the reason to stop. Computed once per step."""
        if not self._log or self._log[-1] != ["suggest"]:
            self._log.append(["suggest"])
        d = self._engine.next_decision()
        if d is None:
            return Suggestion(None, None, None, self._known_estimates({}), _REASON.get(self._engine.stopped_by, "no_actions"))
        err = d.errors.get(d.action)
        return Suggestion(d.action, _finite_or_none(d.gain), _finite_or_none(err), self._known_estimates(d.known),
                          tied=tuple(d.tied))

    def _known_estimates(self, known: dict) -> dict:
        est = self._objective.estimates
        out = {}
        for a, v in known.items():
            e = est.get(a)
            out[a] = e if e is not None and e.value == v else IGEstimate(float(v), float("nan"), 0, 0)
        return out

    def _reveal(self, action, modalities):
        if self._pending_obs is None:
            raise InputError(f"no observation given for action {action!r}")
        return self._pending_obs

    def observe(self, action: str, counts: Mapping | None = None) -> None:
        """Record that ``action`` was taken and what it yielded (``{modality: counts}``).

        ``counts`` may be omitted when the session's cache already holds those
        modalities (the simulated protocol). The action may differ from the
        suggestion; the optimizer goes on from what was really done.

        Each modality is observed once: an action whose modalities are all
        observed already (at the start or by an earlier action) is refused,
        and so are counts of an observed modality that differ from the counts
        it was observed with. (An action yielding an observed and a new
        modality may be given both, as the robot sensed them, when the
        observed one's counts are those given before: nothing is lost.)
        Other counts are refused rather than merged because the session's
        belief and every gain it ranked were computed on the observation as it
        was given: the recognitions of the observed sets are kept and reused,
        and the model's actions are looks at unobserved modalities, so counts
        added to a seen modality would be a look whose gain was never
        estimated and would silently change what the earlier steps were
        conditioned on. A re-sensed view is a new session (or the caller's
        sum of the two histograms as its start).
        """
        if not isinstance(action, str) or action not in self._ap.actions:
            raise InputError(f"unknown action {_short(action)}; the actions are {list(self._ap.actions)}")
        if action in self.history:
            raise InputError(f"action {action!r} has been taken already")
        if counts is not None and not isinstance(counts, Mapping):
            raise InputError("counts must map modality names to count vectors")
        seen = set(self._objective.modalities)
        if set(self._ap.actions[action]) <= seen:
            raise InputError(f"action {action!r} yields only modalities observed already "
                             f"({', '.join(self._ap.actions[action])}): each modality is observed once")
        for m in counts or {}:
            if m in seen and (m not in self._given or not _same_counts(counts[m], self._given[m])):
                raise InputError(f"modality {m!r} is observed already with other counts: each modality is observed "
                                 "once (counts are not merged); give the counts of the new modalities only")
        # every check before the optimizer commits: an error inside it would end it
        if counts is not None:
            extra = [m for m in counts if m not in self._ap.actions[action]]
            if extra:
                raise InputError(f"action {action!r} yields {list(self._ap.actions[action])}, not {extra[0]!r}")
        missing = [m for m in self._ap.actions[action] if m not in self._cache.observed
                   and (counts is None or m not in counts or np.asarray(counts[m]).sum() == 0)]
        if missing:
            raise InputError(f"the observation of action {action!r} lacks modality {missing[0]!r}")
        new = {m: counts[m] for m in counts or {} if m not in self._cache.observed}
        if new:
            self.model.prepare_observation(new, resample=False)
        given = {m: np.asarray(c) for m, c in new.items() if m not in seen}
        self._pending_obs = counts
        try:
            if self._engine.done or action not in self._objective.actions:
                self._objective.commit(action)  # outside the optimizer's choice set: the belief still updates
            else:
                self._engine.take(action)
        finally:
            self._pending_obs = None
        self._log.append(["observe", action, None if counts is None else {m: np.asarray(c).tolist() for m, c in counts.items()}])
        self.history.append(action)
        self.spent += self._costs.get(action, 0.0) if self._costs is not None else 1.0
        self._given.update(given)

    # ------------------------------------------------------------ persistence
    def _fingerprint(self) -> str:
        h = hashlib.sha256()
        for m in self.models:  # one model: as before ensembles
            h.update(json.dumps([list(m.modalities_), m.dims_], sort_keys=True).encode())
            h.update(np.ascontiguousarray(m.category_counts_, dtype=np.float64).tobytes())
        return h.hexdigest()[:16]

    def to_json(self) -> str:
        """The session as JSON text: its parameters, seed and what happened; :meth:`from_json` replays it."""
        if self._params["costs"] is not None:
            self._params["costs"] = {a: float(c) for a, c in self._params["costs"].items()}
        doc = {"format": "mhdp-session", "format_version": _SESSION_FORMAT, "model": self._fingerprint(),
               "seed": self.seed, "params": self._params, "log": self._log}
        return json.dumps(doc, allow_nan=False)

    @classmethod
    def from_json(cls, perceiver, text: str, *, max_work: int | None = MAX_WORK) -> "Session":
        """Resume a session written by :meth:`to_json` on the same model (same posterior, same history).

        ``perceiver`` is the session's perceiver, model, or the sequence of models of an ensemble session.
        The state is checked as strictly as a model file before anything runs: every key (none unknown, none
        missing), type and bound, the settings by their own constructors, the stop rule by :func:`check_stop`,
        the counts by :func:`check_counts`, and its work by :func:`check_work` (``max_work`` Gibbs sweeps per
        decision; None lifts it). Every fault is one :class:`~mhdp.errors.InputError` starting "not an mhdp
        session state:".
        """
        try:
            fingerprint, seed, params, log = _parse_state(text)
            if isinstance(perceiver, ActivePerception):  # the saved session names its own settings and actions
                perceiver = perceiver.models
            ap = as_perceiver(perceiver, params.pop("actions"), params.pop("settings"))
            mc = params.pop("mc")
            check_work(ap, mc, max_work, "the settings")
        except InputError as exc:
            raise InputError(f"not an mhdp session state: {exc}") from None
        try:
            s = cls(ap, log[0][2], mc=mc, random_state=seed, **params)
        except InputError as exc:
            raise InputError(f"not an mhdp session state: {exc}") from None
        if s._fingerprint() != fingerprint:
            raise InputError("this session was made with another model")
        for i, entry in enumerate(log[1:], 1):
            try:
                if entry[0] == "suggest":
                    s.suggest()
                else:
                    s.observe(entry[1], entry[2])
            except InputError as exc:
                raise InputError(f"not an mhdp session state: log[{i}]: {exc}") from None
        return s

    def __repr__(self) -> str:
        return (f"Session(method={self._params['method']!r}, observed={list(self.observed_modalities)}, "
                f"history={self.history}, category={self.category})")


def plan(perceiver, observation: Mapping, stop: StopRule | None = None, method: str = "lazy", random_state=0, *,
         costs=None, cache=None, mc: AdaptiveMC | None = DECISION_MC):
    """Choose the next actions from the observed modalities only (no observation revealed).

    Parameters
    ----------
    perceiver : ActivePerception, MHDP or sequence of MHDP
        The perceiver, or a model or an ensemble from which one is built with
        the default settings (:func:`mhdp.active.as_perceiver`). Over C
        models the value of a set is the mean of the models' values, its
        standard error ``sqrt(sum_c se_c^2) / C``, and the first action's
        near-ties are refined by :meth:`mhdp.active.ActivePerception.decide`;
        one model is that model's plan bit for bit.
    observation : mapping
        Modality -> counts observed (not used with ``cache``).
    stop : StopRule, default=StopRule(budget=1)
        How many actions to plan (``budget``; None: as many as
        ``time_budget`` or the gain rule allow). ``confidence`` needs
        observations revealed: a :class:`Session`.
    method : {"greedy", "lazy", "random"}, default="lazy"
    random_state : None, int or numpy.random.Generator, default=0
        An int is the seed of the object's caches (without ``cache``:
        ``perceiver.caches(seed)``, as a :class:`Session` of that seed
        recognises the object; a Generator or None draws the seed), then the
        stream the virtual-observation seed of each model's part of the
        :class:`~mhdp.objectives.PlanObjective` is drawn from, in model order,
        then the optimizer's.
    cache : RecognitionCache or sequence of RecognitionCache, optional
        The object's recognitions (one cache per model): the plan is made from
        their recognitions of everything they hold and ``observation`` is
        not used.
    mc : AdaptiveMC or None, default=DECISION_MC
        Only its decision part is used: the first action's near-ties draw
        more recognitions and a remaining tie is broken by rule
        (:meth:`mhdp.active.ActivePerception.decide`; the result's ``ties``); the single
        IGs returned are then the means over the draws. None: one
        recognition.
    costs : dict, optional
        Action -> cost: cost-benefit selection (see :func:`mhdp.selection.greedy`).

    Returns
    -------
    (SelectionResult, dict, Recognition)
        The plan; the IG of every candidate action on its own (an
        :class:`~mhdp.infogain.IGEstimate` each; the mean over the models,
        ``n_samples`` every model's); and the recognition the plan was made
        from (the first model's).
    """
    stop = StopRule(budget=1) if stop is None else stop
    if not isinstance(stop, StopRule):
        raise InputError(f"stop must be a StopRule, got {type(stop).__name__}")
    if stop.confidence is not None:
        raise InputError("a plan reveals no observation: the confidence rule needs a Session")
    rng = check_random_state(random_state)
    ap = as_perceiver(perceiver)
    if cache is None:
        caches = ap.caches(object_seed(random_state) if is_int(random_state) else spawn_seed(rng))
        for c in caches:
            c.add(observation)
    else:
        caches = ap.check_caches(cache)
    candidates = remaining_actions(ap.actions, caches[0].observed)
    if not candidates:
        raise InputError("every action's modalities are observed already: nothing to plan")
    obj = PlanObjective(ap, [c(c.observed) for c in caches], candidates, random_state=rng, caches=caches, mc=mc)
    n_samples = ap.n_samples * ap.n_models
    single = {a: IGEstimate(obj.value([a]), obj.errors[frozenset([a])], n_samples, 0) for a in candidates}
    # planning reveals nothing, so the posterior's confidence cannot change: that rule does not apply
    res = _sel.select(obj, method, dataclasses.replace(stop, confidence=None), random_state=rng, costs=costs)
    if obj.decided is not None:
        single.update(obj.decided.estimates)
    return res, single, obj.recognition
