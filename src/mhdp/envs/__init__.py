"""Gymnasium environments for active perception on a fitted MHDP (optional extra ``mhdp[gym]``).

Importing this package registers ``mhdp/ActivePerception-v0``::

    import gymnasium
    import mhdp.envs  # noqa: F401  (registers the environment)

    env = gymnasium.make("mhdp/ActivePerception-v0", model=model, dataset=test, initial=["m1"])

See :class:`~mhdp.envs.active_perception.ActivePerceptionEnv` for the spaces and
rewards, and :mod:`mhdp.envs.policies` for the greedy-IG and random baselines.
"""

from __future__ import annotations

try:
    import gymnasium as _gym
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "mhdp.envs needs gymnasium (>= 1.0): install the extra with  pip install 'mhdp[gym]'"
    ) from exc

from .active_perception import ENV_ID, ActivePerceptionEnv
from .policies import GreedyIGPolicy, RandomPolicy, FixedOrderPolicy, PosteriorPrediction, fit_fixed_order, run_episode

__all__ = [
    "ENV_ID",
    "ActivePerceptionEnv",
    "GreedyIGPolicy",
    "RandomPolicy",
    "FixedOrderPolicy",
    "PosteriorPrediction",
    "fit_fixed_order",
    "run_episode",
    "register",
]


def register() -> None:
    """Register ``mhdp/ActivePerception-v0`` with Gymnasium (done on import; calling it again is harmless)."""
    if ENV_ID not in _gym.registry:
        _gym.register(id=ENV_ID, entry_point="mhdp.envs.active_perception:ActivePerceptionEnv")


register()
