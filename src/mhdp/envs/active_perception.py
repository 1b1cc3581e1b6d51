"""``mhdp/ActivePerception-v0``: choose which modality to sense next, one test object per episode.

The belief is a :class:`mhdp.session.Session` on the fitted model, so the
environment and the library agree on every posterior: the observation
``"posterior"`` is exactly ``env.unwrapped.session.posterior``, and the
greedy-IG baseline (:class:`mhdp.envs.policies.GreedyIGPolicy`) plays the
session's own suggestions.

Prediction convention (ap-gym)
------------------------------
With ``prediction=True`` the action is ``{"action": int, "prediction": logits}``
as in ap-gym's ``ActivePerceptionEnv`` (an inner action plus a prediction of the
target, here the reference category among the C + 1 entries of the posterior);
the reward is the base reward minus the prediction loss, ap-gym's normalised
cross entropy ``-log softmax(logits)[target] / log(C + 1)`` (1 for a blind
uniform guess, 0 for a sure right one), and ``info`` carries
``info["base_reward"]`` and ``info["prediction"] = {"target", "loss"}``.
The logits must be finite (NaN or infinity is refused with an InputError); a
predicted probability below the smallest normal double counts as that one
(:data:`MIN_LOG_PROB`), so the loss is at most about ``708 / log(C + 1)`` and
every reward is finite.
"""

from __future__ import annotations

import math
from typing import Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .._validation import check_int, check_positive, check_real, spawn_seed
from ..active import RecognitionSettings, as_perceiver, kl_divergence
from ..data import Dataset
from ..errors import InputError

__all__ = ["ENV_ID", "ActivePerceptionEnv", "STOP"]

#: The id :mod:`mhdp.envs` registers.
ENV_ID = "mhdp/ActivePerception-v0"
#: Name of the extra action that ends the episode (present when costs are given).
STOP = "stop"

_REWARDS = ("kl", "accuracy")
_OBSERVATIONS = ("posterior", "raw")


#: The smallest log-probability a prediction's loss uses: a probability below the smallest normal double counts
#: as that one, so that the loss (at most ``-MIN_LOG_PROB / log(C + 1)``) and the reward stay finite.
MIN_LOG_PROB = math.log(np.finfo(np.float64).tiny)


def _log_softmax(x: np.ndarray) -> np.ndarray:
    """log softmax of finite logits, floored at :data:`MIN_LOG_PROB` (finite for any finite input)."""
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(over="ignore"):
        z = x - np.max(x)  # <= 0; a gap beyond the float range overflows to -inf, floored below
    return np.maximum(z - math.log(np.sum(np.exp(z))), MIN_LOG_PROB)


def reference_categories(model, dataset: Dataset, reference=None, train_labels=None) -> np.ndarray | None:
    """The category each object of ``dataset`` should be recognised as (:func:`mhdp.protocol.reference_categories`).

    ``reference``: ``"twin"`` (the training object of the same id), ``"labels"``
    (the category holding most training objects of the object's label; the
    training labels are ``train_labels`` or the model's ``training_labels_``),
    an array of categories, or None: twins when every id is a training id,
    else labels when both sides have them, else None (no reference: only the
    KL reward is available).
    """
    from ..protocol import reference_categories as _reference

    if reference is not None and not isinstance(reference, str):
        return _reference(model, dataset, reference, train_labels=train_labels)[0]
    if reference not in (None, "twin", "labels"):
        raise InputError(f"reference must be None, 'twin', 'labels' or an array of categories, got {reference!r}")
    rules = {"twin": ["twins"], "labels": ["labels"], None: ["twins", "labels"]}[reference]
    for i, rule in enumerate(rules):
        try:
            return _reference(model, dataset, rule, train_labels=train_labels)[0]
        except InputError:
            if reference is not None and i == len(rules) - 1:
                raise
    return None


class ActivePerceptionEnv(gym.Env):
    """Active perception on a fitted MHDP as a Gymnasium environment.

    Each episode is one object of ``dataset`` (drawn by the seeded
    :meth:`reset`, or ``options={"object": j}``). The agent starts with the
    ``initial`` modalities observed and picks actions, each revealing the
    object's histograms of the modalities it yields.

    Parameters
    ----------
    perceiver : ActivePerception, MHDP or sequence of MHDP
        The perceiver whose sessions are the belief, or a fitted model (or
        an ensemble) from which one is built with ``actions`` and ``settings``
        (:func:`mhdp.active.as_perceiver`).
    dataset : Dataset
        The test objects, with the model's modalities and bins; every object
        must have counts in every modality.
    initial : sequence of str, optional
        Modalities observed at the start (default: none; the belief is the
        prior).
    costs : mapping, optional
        Action -> positive cost. When given, the action space gets a last
        action ``"stop"`` that ends the episode.
    reward : {"kl", "accuracy"}, default="kl"
        ``"kl"``: the decrease of KL(P(k | all modalities) || P(k | observed))
        at each step (the return telescopes to the initial KL minus the final
        one). ``"accuracy"``: +1 on the last step when the final most
        probable category is the reference category. Both minus
        ``cost_weight`` × the action's cost (1 per action without costs).
    observation : {"posterior", "raw"}, default="posterior"
        ``"posterior"``: ``{"posterior": (C+1,) belief, "taken": mask}``.
        ``"raw"``: ``{"counts": {modality: (d_m,) histogram so far, zeros if
        not taken}, "taken": mask}``, for agents that learn their own belief.
        ``taken[i]`` is 1 when action i yields nothing new.
    cost_weight : float, default=0.0
        Weight of the costs in the reward.
    settings : RecognitionSettings, optional
        How objects are recognised (and IGs estimated): default the
        perceiver's, else ``RecognitionSettings()``.
    actions : mapping, optional
        Action -> modalities (default: the perceiver's, else the model's
        actions, else one per modality).
    max_steps : int, optional
        Truncate the episode after this many steps (default: never; the
        episode ends when every action is taken or on ``"stop"``).
    prediction : bool, default=False
        Follow ap-gym: the action is a dict ``{"action", "prediction"}`` and
        the prediction's normalised cross entropy against the reference
        category is subtracted from the reward (see the module docstring).
    reference, train_labels
        How the reference category is found; see :func:`reference_categories`.
        Needed for ``reward="accuracy"`` and ``prediction=True``.
    session_options : mapping, optional
        Extra keyword arguments for :class:`mhdp.session.Session` (``method``,
        ``stop`` (a :class:`mhdp.selection.StopRule`), ``mc``...): they shape the
        session's suggestions, hence :class:`~mhdp.envs.policies.GreedyIGPolicy`.
    render_mode : None
        No rendering.

    Attributes
    ----------
    action_names : list of str
        The name of each discrete action (``"stop"`` last when present).
    session : mhdp.session.Session
        The belief of the current episode.
    full_posterior : ndarray
        The posterior from all modalities of the current object.
    reference : ndarray or None
        The reference category of every object.
    """

    metadata = {"render_modes": []}

    def __init__(self, perceiver, dataset, initial=None, costs=None, reward="kl", observation="posterior",
                 cost_weight=0.0, settings=None, actions=None, max_steps=None, prediction=False, reference=None,
                 train_labels=None, session_options=None, render_mode=None):
        from ..session import Session  # the library's belief; imported here so the env always uses the current one

        self._Session = Session
        if settings is not None and not isinstance(settings, RecognitionSettings):
            raise InputError(f"settings must be a RecognitionSettings, got {type(settings).__name__}")
        self.perceiver = as_perceiver(perceiver, actions, settings)
        model = self.perceiver.model
        if not isinstance(dataset, Dataset):
            raise InputError(f"dataset must be an mhdp.data.Dataset, got {type(dataset).__name__}")
        for m in model.modalities_:
            if m not in dataset.counts:
                raise InputError(f"the dataset has no modality {m!r}; the model has {list(model.modalities_)}")
            if dataset.counts[m].shape[1] != model.dims_[m]:
                raise InputError(f"modality {m!r}: the dataset has {dataset.counts[m].shape[1]} bins, the model {model.dims_[m]}")
            empty = np.flatnonzero(dataset.counts[m].sum(axis=1) == 0)
            if empty.size:
                raise InputError(f"object {dataset.object_ids[empty[0]]!r} has no counts in modality {m!r}: "
                                 "every test object needs every modality")
        if reward not in _REWARDS:
            raise InputError(f"reward must be one of {_REWARDS}, got {reward!r}")
        if observation not in _OBSERVATIONS:
            raise InputError(f"observation must be one of {_OBSERVATIONS}, got {observation!r}")
        if render_mode is not None:
            raise InputError(f"render_mode must be None (no rendering), got {render_mode!r}")
        self.model = model
        self.dataset = dataset
        self.reward_type = reward
        self.observation_type = observation
        self.cost_weight = check_real("cost_weight", cost_weight, minimum=0.0)
        self.actions = self.perceiver.actions
        self.initial = tuple(initial) if initial is not None else ()
        if isinstance(initial, str):
            self.initial = (initial,)
        for m in self.initial:
            if m not in model.modalities_:
                raise InputError(f"initial: unknown modality {m!r}; the model has {list(model.modalities_)}")
        if costs is not None:
            if not isinstance(costs, Mapping):
                raise InputError("costs must map every action to a positive number")
            if STOP in self.actions:
                raise InputError(f"an action is named {STOP!r}: with costs that name is kept for the stop action")
            missing = [a for a in self.actions if a not in costs]
            if missing:
                raise InputError(f"costs: no cost for actions {missing}")
            unknown = [a for a in costs if a not in self.actions]
            if unknown:
                raise InputError(f"costs: unknown actions {unknown}; the actions are {list(self.actions)}")
            costs = {a: check_positive(f"cost of {a!r}", costs[a]) for a in self.actions}
        self.costs = costs
        self.max_steps = None if max_steps is None else check_int("max_steps", max_steps, minimum=1)
        self.prediction = bool(prediction)
        self.session_options = dict(session_options or {})
        for k in ("actions", "costs", "settings", "random_state"):
            if k in self.session_options:
                raise InputError(f"session_options: {k!r} is set by the environment itself")
        self.reference = reference_categories(model, dataset, reference, train_labels)
        if self.reference is None and (reward == "accuracy" or self.prediction):
            raise InputError("reward='accuracy' and prediction=True need a reference category per object: "
                             "test ids matching training ids, or train_labels with labelled test objects, or reference=")
        self.render_mode = None
        if not self.initial:
            try:  # the contract lets a session start from nothing; say so early if this one does not
                Session(self.perceiver, {}, random_state=0)
            except InputError as exc:
                raise InputError(f"initial: name the modalities observed at the start ({exc})") from None

        self.action_names = list(self.actions) + ([STOP] if costs is not None else [])
        self.n_actions = len(self.actions)
        self._index = {a: i for i, a in enumerate(self.action_names)}
        C1 = model.n_categories_ + 1
        taken = spaces.MultiBinary(self.n_actions)
        if observation == "posterior":
            self.observation_space = spaces.Dict(
                {"posterior": spaces.Box(0.0, 1.0, shape=(C1,), dtype=np.float64), "taken": taken})
        else:
            self.observation_space = spaces.Dict({
                "counts": spaces.Dict({m: spaces.Box(0.0, float(max(1, dataset.counts[m].max())), shape=(model.dims_[m],),
                                                     dtype=np.float64) for m in model.modalities_}),
                "taken": taken,
            })
        inner = spaces.Discrete(len(self.action_names))
        if self.prediction:
            self.inner_action_space = inner
            self.prediction_space = spaces.Box(-np.inf, np.inf, shape=(C1,), dtype=np.float64)
            self.prediction_target_space = spaces.Discrete(C1)
            self.action_space = spaces.Dict({"action": inner, "prediction": self.prediction_space})
        else:
            self.action_space = inner
        self.session = None
        self.full_posterior = None
        self._j = None

    # ------------------------------------------------------------------ helpers
    def _cost(self, action: str) -> float:
        return self.costs[action] if self.costs is not None else 1.0

    def _kl(self) -> float:
        return kl_divergence(self.full_posterior, self.session.posterior)

    def _taken(self) -> np.ndarray:
        remaining = set(self.session.remaining)
        return np.array([a not in remaining for a in self.actions], dtype=np.int8)

    def action_masks(self) -> np.ndarray:
        """Boolean mask of the actions worth taking now (not yet taken; ``"stop"`` always)."""
        mask = self._taken() == 0
        if self.costs is not None:
            mask = np.append(mask, True)
        return mask

    def _obs(self):
        taken = self._taken()
        if self.observation_type == "posterior":
            return {"posterior": np.clip(np.asarray(self.session.posterior, dtype=np.float64), 0.0, 1.0), "taken": taken}
        counts = {}
        for m in self.model.modalities_:
            counts[m] = (self.dataset.counts[m][self._j].astype(np.float64) if m in self._seen
                         else np.zeros(self.model.dims_[m], dtype=np.float64))
        return {"counts": counts, "taken": taken}

    def _info(self, **extra):
        ref = None if self.reference is None else int(self.reference[self._j])
        info = {
            "object": int(self._j),
            "object_id": self.dataset.object_ids[self._j],
            "action_mask": self.action_masks().astype(np.int8),
            "kl": float(self._kl()),
            "category": int(self.session.category),
            "reference": ref,
            "correct": None if ref is None else bool(self.session.category == ref),
            "spent": float(self._spent),
            "history": list(self.session.history),
            "steps": int(self._steps),
            "stop_action": self._index.get(STOP),
        }
        info.update(extra)
        return info

    def _parse_action(self, action):
        pred = None
        if self.prediction:
            if not isinstance(action, Mapping) or "action" not in action or "prediction" not in action:
                raise InputError("with prediction=True an action is {'action': int, 'prediction': logits}")
            n = self.prediction_space.shape[0]
            try:
                pred = np.asarray(action["prediction"], dtype=np.float64)
            except (TypeError, ValueError, OverflowError):
                raise InputError(f"prediction must be {n} finite logits (numbers)") from None
            if pred.shape != self.prediction_space.shape:
                raise InputError(f"prediction must be {n} finite logits, got shape {pred.shape}")
            if not np.isfinite(pred).all():
                raise InputError(f"prediction must be {n} finite logits: no NaN or infinity (the loss of an infinite "
                                 "logit is undefined)")
            action = action["action"]
        a = np.asarray(action)
        if a.shape != () or not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"an action is an integer in 0..{len(self.action_names) - 1}, got {action!r}")
        i = check_int("action", int(a), minimum=0, maximum=len(self.action_names) - 1)
        return i, pred

    # --------------------------------------------------------------- gym API
    def reset(self, *, seed=None, options=None):
        """Start an episode: ``options={"object": j}`` picks object ``j`` (0-based), else a seeded draw."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"object"}
        if unknown:
            raise InputError(f"reset options: unknown keys {sorted(unknown)}; the only one is 'object'")
        if options.get("object") is not None:
            j = check_int("object", options["object"], minimum=0, maximum=self.dataset.n_objects - 1)
        else:
            j = int(self.np_random.integers(self.dataset.n_objects))
        seed_full = spawn_seed(self.np_random)
        seed_session = spawn_seed(self.np_random)
        self._j = j
        full = self.dataset.observation(j, self.model.modalities_)
        ref_session = self._Session(self.perceiver, full, random_state=seed_full)
        self.full_posterior = np.asarray(ref_session.posterior, dtype=np.float64)
        observed = self.dataset.observation(j, self.initial)
        self._seen = set(self.initial)
        self.session = self._Session(self.perceiver, observed, costs=self.costs, random_state=seed_session,
                                     **self.session_options)
        self._spent = 0.0
        self._steps = 0
        self._done = False
        return self._obs(), self._info()

    def step(self, action):
        """Take an action; see the class docstring for the reward."""
        if self.session is None or self._done:
            raise InputError("call reset() before step() (the episode is over or not started)")
        i, pred = self._parse_action(action)
        name = self.action_names[i]
        kl_before = self._kl()
        terminated = False
        repeated = False
        if name == STOP and self.costs is not None:
            terminated = True
            cost = 0.0
        elif name not in self.session.remaining:
            repeated = True  # nothing new: the step and its cost are wasted
            cost = self._cost(name)
        else:
            mods = self.actions[name]
            new = [m for m in mods if m not in self._seen]  # a session observes each modality once
            self.session.observe(name, self.dataset.observation(self._j, new))
            self._seen.update(mods)
            cost = self._cost(name)
        self._spent += cost
        self._steps += 1
        if not self.session.remaining:
            terminated = True
        truncated = bool(not terminated and self.max_steps is not None and self._steps >= self.max_steps)
        if self.reward_type == "kl":
            base = kl_before - self._kl()
        else:
            end = terminated or truncated
            base = float(end and int(self.session.category) == int(self.reference[self._j]))
        base -= self.cost_weight * cost
        extra = {"action": name, "repeated": repeated, "cost": float(cost)}
        reward = base
        if self.prediction:
            target = int(self.reference[self._j])
            loss = float(-_log_softmax(pred)[target] / math.log(self.prediction_space.shape[0]))
            reward = base - loss
            extra["base_reward"] = float(base)
            extra["prediction"] = {"target": target, "loss": loss}
        self._done = terminated or truncated
        return self._obs(), float(reward), bool(terminated), truncated, self._info(**extra)

    def render(self):
        """No rendering (``render_mode`` is always None)."""
        return None
