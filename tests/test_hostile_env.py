"""The Gymnasium environment as a hostile agent or caller would use it: bad construction arguments, bad actions,
and predictions that are not probabilities get one clear InputError; extreme but finite predictions a finite
reward. Every case is a row of a table."""

import math

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="gymnasium is not installed (pip install 'mhdp[gym]')")

import mhdp.envs  # noqa: E402,F401  (registers the environment)
from mhdp.active import RecognitionSettings  # noqa: E402
from mhdp.envs import ENV_ID  # noqa: E402
from mhdp.envs.active_perception import MIN_LOG_PROB  # noqa: E402
from mhdp.errors import InputError  # noqa: E402

K = 200


@pytest.fixture(scope="module")
def small(fitted_synthetic, synthetic_small):
    return fitted_synthetic, synthetic_small.subset(objects=range(12))


def make(small, **kw):
    model, test = small
    kw.setdefault("initial", ["m1"])
    kw.setdefault("settings", RecognitionSettings(n_samples=K))
    return gym.make(ENV_ID, perceiver=model, dataset=test, **kw)


@pytest.mark.parametrize("kw, match", [
    ({"reward": "x"}, "reward"), ({"observation": "x"}, "observation"), ({"initial": ["nope"]}, "initial"),
    ({"costs": {"m1": 1.0}}, "costs"), ({"settings": {"n_samples": K}}, "settings"), ({"cost_weight": -1}, "cost_weight"),
    ({"max_steps": 0}, "max_steps"),
    ({"session_options": {"settings": RecognitionSettings(n_samples=3)}}, "session_options")])
def test_bad_construction_is_one_clear_error(small, kw, match):
    with pytest.raises(InputError, match=match):
        make(small, **kw)


@pytest.mark.parametrize("call, match", [
    (lambda env: env.unwrapped.step(99), "action"), (lambda env: env.unwrapped.step(1.5), "action"),
    (lambda env: env.reset(options={"object": 12}), "object")])
def test_bad_steps_and_resets_are_one_clear_error(small, call, match):
    env = make(small)
    env.reset(seed=0)
    with pytest.raises(InputError, match=match):
        call(env)


_HUGE = np.finfo(np.float64).max


@pytest.mark.parametrize("make_logits, error", [
    (lambda C1, t: np.full(C1, np.inf), "finite logits"),
    (lambda C1, t: np.full(C1, -np.inf), "finite logits"),
    (lambda C1, t: np.where(np.arange(C1) == t, np.inf, 0.0), "finite logits"),
    (lambda C1, t: np.where(np.arange(C1) == t, -np.inf, 0.0), "finite logits"),
    (lambda C1, t: np.full(C1, np.nan), "finite logits"),
    (lambda C1, t: np.zeros(C1 + 1), "shape"),
    (lambda C1, t: ["a"] * C1, "numbers"),
    (lambda C1, t: [[1.0], [1.0, 2.0]], "numbers"),
    # finite but extreme: the loss is floored, never inf or NaN
    (lambda C1, t: np.where(np.arange(C1) == t, -_HUGE, _HUGE), None),
    (lambda C1, t: np.where(np.arange(C1) == t, -1e300, 0.0), None),
    (lambda C1, t: np.where(np.arange(C1) == t, _HUGE, -_HUGE), None),
    (lambda C1, t: np.full(C1, _HUGE), None),
    (lambda C1, t: np.full(C1, -_HUGE), None),
])
def test_hostile_predictions_give_a_clear_error_or_a_finite_reward(small, make_logits, error):
    env = make(small, prediction=True)
    C1 = env.unwrapped.model.n_categories_ + 1
    _, info = env.reset(seed=0, options={"object": 0})
    logits = make_logits(C1, info["reference"])
    if error is not None:
        with pytest.raises(InputError, match=error):
            env.unwrapped.step({"action": 1, "prediction": logits})
        return
    _, r, _, _, info = env.unwrapped.step({"action": 1, "prediction": logits})
    loss = info["prediction"]["loss"]
    assert math.isfinite(r) and math.isfinite(loss) and 0 <= loss <= -MIN_LOG_PROB / math.log(C1) + 1e-9
    assert r == pytest.approx(info["base_reward"] - loss, abs=1e-9)
