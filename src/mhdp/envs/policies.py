"""Baseline policies for ``mhdp/ActivePerception-v0``, all called as ``policy(observation, info) -> action``.

* :class:`GreedyIGPolicy` plays the environment's session suggestion (the
  action of highest expected information gain, per unit cost with costs);
* :class:`RandomPolicy` a uniform draw among the actions not yet taken;
* :class:`FixedOrderPolicy` a fixed order of actions, e.g. the one
  :func:`fit_fixed_order` learns on training episodes (a simple open-loop
  learned baseline);
* :class:`PosteriorPrediction` wraps any of them for ``prediction=True``
  environments (ap-gym's convention), predicting the session's log posterior.

:func:`run_episode` plays one episode and returns its return.
"""

from __future__ import annotations

import numpy as np

from .._validation import check_int, check_random_state, check_real
from ..errors import InputError
from .active_perception import STOP

__all__ = ["GreedyIGPolicy", "RandomPolicy", "FixedOrderPolicy", "PosteriorPrediction", "fit_fixed_order", "run_episode"]


def _mask(info) -> np.ndarray:
    try:
        return np.asarray(info["action_mask"], dtype=bool)
    except (KeyError, TypeError):
        raise InputError("the policy needs the environment's info dict (with 'action_mask')") from None


class _Policy:
    def __call__(self, observation, info):
        return self.act(observation, info)


class GreedyIGPolicy(_Policy):
    """The session's suggestion: the action of highest expected information gain.

    Parameters
    ----------
    env : gymnasium.Env
        The environment (wrapped or not) whose session is asked; with costs, a
        suggestion of ``None`` (a stopping rule fired, see ``session_options``)
        plays ``"stop"``.

    Attributes
    ----------
    last_suggestion : mhdp.session.Suggestion or None
        The suggestion behind the last action.
    """

    def __init__(self, env):
        self.env = env.unwrapped
        self.last_suggestion = None

    def act(self, observation, info):
        """The index of the suggested action (or of ``"stop"``)."""
        env = self.env
        sug = env.session.suggest()
        self.last_suggestion = sug
        if sug.action is not None:
            return env.action_names.index(sug.action)
        if STOP in env.action_names:
            return env.action_names.index(STOP)
        mask = _mask(info)
        return int(np.flatnonzero(mask)[0]) if mask.any() else 0


class RandomPolicy(_Policy):
    """A uniform draw among the actions not yet taken.

    Parameters
    ----------
    random_state : None, int or numpy.random.Generator
    stop_probability : float, default=0.0
        With a ``"stop"`` action, the chance of stopping at each step
        (otherwise the random policy never stops early).
    """

    def __init__(self, random_state=None, stop_probability=0.0):
        self.random_state = random_state
        self.stop_probability = check_real("stop_probability", stop_probability, minimum=0.0, maximum=1.0)
        self._rng = check_random_state(random_state)

    def act(self, observation, info):
        """A random index among the actions the mask allows."""
        mask = _mask(info)
        stop = info.get("stop_action")
        allowed = np.flatnonzero(mask)
        if stop is not None:
            allowed = allowed[allowed != stop]
            if allowed.size == 0 or self._rng.random() < self.stop_probability:
                return int(stop)
        if allowed.size == 0:
            return 0
        return int(allowed[self._rng.integers(allowed.size)])


class FixedOrderPolicy(_Policy):
    """Take the actions in a fixed order (skipping those already taken); ``"stop"`` after the last, if any."""

    def __init__(self, env, order):
        self.env = env.unwrapped
        names = self.env.action_names
        for a in order:
            if a not in names:
                raise InputError(f"unknown action {a!r}; the actions are {names}")
        self.order = list(order)

    def act(self, observation, info):
        """The first action of the order the mask still allows."""
        mask = _mask(info)
        names = self.env.action_names
        for a in self.order:
            i = names.index(a)
            if mask[i] and a != STOP:
                return i
        if STOP in names:
            return names.index(STOP)
        free = np.flatnonzero(mask)
        return int(free[0]) if free.size else 0


class PosteriorPrediction(_Policy):
    """Wrap a policy for ``prediction=True`` (ap-gym's ``{"action", "prediction"}`` actions).

    The prediction is the log of the session's posterior (floored at 1e-12):
    the model's own belief, as logits.
    """

    def __init__(self, policy, env):
        self.policy = policy
        self.env = env.unwrapped

    def act(self, observation, info):
        """``{"action": policy(observation, info), "prediction": log posterior}``."""
        a = self.policy(observation, info)
        post = np.asarray(self.env.session.posterior, dtype=np.float64)
        return {"action": int(a), "prediction": np.log(np.maximum(post, 1e-12))}


def run_episode(env, policy, *, seed=None, options=None):
    """Play one episode; returns ``(return, steps, last_info)``."""
    obs, info = env.reset(seed=seed, options=options)
    total, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = env.step(policy(obs, info))
        total += r
        steps += 1
        if term or trunc:
            return total, steps, info


def fit_fixed_order(env, objects, n_steps=None, seed=0):
    """Learn a fixed order of actions greedily on training episodes (a simple learned baseline).

    Position by position, the action (among those not in the order yet)
    with the highest mean reward over ``objects`` at that position, the
    earlier positions played as learned. Each object's episode is played
    once up to the position; every candidate is tried on a copy of the
    environment there (the model and data are shared, not copied), or, when
    the session cannot be copied, on a replay of the episode from its reset
    (same seed, same result).

    Parameters
    ----------
    env : gymnasium.Env
        An ``mhdp/ActivePerception-v0`` environment (its reward is the one learned).
    objects : sequence of int
        The (training) objects to learn on.
    n_steps : int, optional
        Length of the order (default: all actions).
    seed : int
        Each object's episode is reset with ``seed + j``.

    Returns
    -------
    list of str
        Shorter than ``n_steps`` when the episodes end before (``max_steps``).
    """
    import copy

    base = env.unwrapped
    acts = [a for a in base.action_names if a != STOP]
    n_steps = len(acts) if n_steps is None else check_int("n_steps", n_steps, minimum=1, maximum=len(acts))
    objects = [int(j) for j in objects]

    def action(name):
        i = base.action_names.index(name)
        return {"action": i, "prediction": np.zeros(base.prediction_space.shape)} if base.prediction else i

    order = []
    copyable = True
    for _ in range(n_steps):
        totals = None
        reached = 0
        for j in objects:
            _, info = base.reset(seed=int(seed) + j, options={"object": j})
            if totals is None:  # the actions the initial modalities leave worth taking
                totals = {a: 0.0 for i, a in enumerate(acts) if info["action_mask"][i] and a not in order}
            over = False
            for a in order:
                *_, term, trunc, _ = base.step(action(a))
                if term or trunc:
                    over = True
                    break
            if over:
                continue
            reached += 1
            memo = {id(base.model): base.model, id(base.dataset): base.dataset}
            for cand in totals:
                trial = None
                if copyable:
                    try:
                        trial = copy.deepcopy(base, memo=dict(memo))
                    except TypeError:  # a session that cannot be copied (a generator, a lock): replay instead
                        copyable = False
                if trial is None:
                    trial = base
                    trial.reset(seed=int(seed) + j, options={"object": j})
                    for a in order:
                        trial.step(action(a))
                totals[cand] += trial.step(action(cand))[1]
        if not totals or not reached:  # every episode ends before this position
            break
        order.append(max(totals, key=lambda a: totals[a]))
    return order
