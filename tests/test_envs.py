"""The Gymnasium environment mhdp/ActivePerception-v0 and its baseline policies."""

import math

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="gymnasium is not installed (pip install 'mhdp[gym]')")
import mhdp.session as session_mod  # noqa: E402

from gymnasium.utils.env_checker import check_env  # noqa: E402

import mhdp.envs  # noqa: E402,F401
from mhdp.data import Dataset  # noqa: E402
from mhdp.envs import ENV_ID, ActivePerceptionEnv, FixedOrderPolicy, GreedyIGPolicy, PosteriorPrediction, RandomPolicy, run_episode  # noqa: E402
from mhdp.envs.active_perception import reference_categories  # noqa: E402
from mhdp.active import RecognitionSettings, kl_divergence  # noqa: E402
from mhdp.errors import InputError  # noqa: E402

K = 200  # posterior samples: enough for the mechanics tested here


@pytest.fixture(scope="module")
def small(fitted_synthetic, synthetic_small):
    """The fitted synthetic model and its first 12 objects (ids match the training ones)."""
    return fitted_synthetic, synthetic_small.subset(objects=range(12))


def make(small, **kw):
    model, test = small
    kw.setdefault("initial", ["m1"])
    kw.setdefault("settings", RecognitionSettings(n_samples=K))
    return gym.make(ENV_ID, perceiver=model, dataset=test, **kw)


def test_registered_and_spaces(small):
    model, test = small
    env = make(small)
    base = env.unwrapped
    assert isinstance(base, ActivePerceptionEnv)
    assert env.action_space == gym.spaces.Discrete(20)
    assert base.action_names == [f"m{i}" for i in range(1, 21)]
    assert env.observation_space["posterior"].shape == (model.n_categories_ + 1,)
    assert env.observation_space["taken"].n == 20
    costs = {a: 1.0 + i for i, a in enumerate(base.action_names)}
    env2 = make(small, costs=costs)
    assert env2.action_space == gym.spaces.Discrete(21)
    assert env2.unwrapped.action_names[-1] == "stop"


@pytest.mark.parametrize("kw", [
    {},
    {"observation": "raw"},
    {"reward": "accuracy", "costs": {f"m{i}": float(i) for i in range(1, 21)}, "cost_weight": 0.1},
    {"prediction": True, "max_steps": 3},
])
@pytest.mark.filterwarnings("ignore:.*(infinity|symmetric and normalized).*:UserWarning")
def test_check_env_passes(small, kw):
    env = make(small, **kw)
    check_env(env.unwrapped, skip_render_check=True)


def test_seeded_resets_are_reproducible(small):
    a, b = make(small), make(small)
    oa, ia = a.reset(seed=7)
    ob, ib = b.reset(seed=7)
    assert ia["object"] == ib["object"]
    np.testing.assert_array_equal(oa["posterior"], ob["posterior"])
    for _ in range(3):
        act = int(np.flatnonzero(ia["action_mask"])[0])
        oa, ra, *_, ia = a.step(act)
        ob, rb, *_, ib = b.step(act)
        np.testing.assert_array_equal(oa["posterior"], ob["posterior"])
        assert ra == rb
    objects = {a.reset(seed=s)[1]["object"] for s in range(30)}
    assert len(objects) > 3  # the seed picks the object
    _, info = a.reset(seed=3, options={"object": 5})
    assert info["object"] == 5 and info["object_id"] == "object06"


def test_observation_is_the_sessions_belief(small):
    model, test = small
    env = make(small)
    obs, info = env.reset(seed=0, options={"object": 2})
    s = env.unwrapped.session
    assert isinstance(s, session_mod.Session)
    np.testing.assert_allclose(obs["posterior"], np.clip(s.posterior, 0, 1), rtol=0, atol=1e-15)
    assert obs["taken"][0] == 1 and obs["taken"][1:].sum() == 0  # m1 observed from the start
    obs, r, term, trunc, info = env.step(4)
    assert s.history == ["m5"] and info["history"] == ["m5"]
    assert obs["taken"][4] == 1 and obs["taken"].sum() == 2
    assert info["action_mask"][4] == 0
    np.testing.assert_allclose(obs["posterior"], np.clip(s.posterior, 0, 1), atol=1e-15)
    assert info["category"] == s.category


def test_kl_reward_is_the_decrease_of_kl_to_full_information(small):
    env = make(small)
    obs, info = env.reset(seed=1, options={"object": 0})
    base = env.unwrapped
    kl0 = info["kl"]
    assert kl0 == pytest.approx(kl_divergence(base.full_posterior, obs["posterior"]), abs=1e-12)
    assert kl0 > 0.05  # m1 alone says little: there is something to gain
    total, prev, steps = 0.0, kl0, 0
    term = False
    while not term:
        obs, r, term, trunc, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
        assert r == pytest.approx(prev - info["kl"], abs=1e-12)
        prev = info["kl"]
        total += r
        steps += 1
        assert not trunc
    assert steps == 19  # every action but the initial one, then the episode ends
    assert total == pytest.approx(kl0 - info["kl"], abs=1e-9)
    # all modalities seen: the belief is the full-information posterior up to Monte Carlo noise
    assert info["kl"] < 0.1 * max(kl0, 0.5)


def test_accuracy_reward_and_reference(small):
    model, test = small
    env = make(small, reward="accuracy", max_steps=2)
    _, info = env.reset(seed=0, options={"object": 4})
    assert info["reference"] == int(model.training_argmax_[4])  # training twin by id
    _, r1, term, trunc, info = env.step(1)
    assert r1 == 0.0 and not term and not trunc
    _, r2, term, trunc, info = env.step(2)
    assert trunc and not term
    assert r2 == float(info["category"] == info["reference"])


def test_reference_by_labels(small):
    model, train = small[0], None
    from mhdp.datasets import synthetic

    full = synthetic(random_state=0)
    # test objects under new ids: the reference comes from the training labels
    test = Dataset(full.modalities, {m: full.counts[m][:6] for m in full.modalities},
                   [f"t{j}" for j in range(6)], full.labels[:6])
    ref = reference_categories(model, test, None, train_labels=full.labels)
    for j in range(6):
        members = model.training_argmax_[full.labels == full.labels[j]]
        assert ref[j] == np.bincount(members).argmax()
    # the model keeps its training labels: without train_labels they are used
    assert np.array_equal(reference_categories(model, test, None), ref)
    unlabelled = Dataset(test.modalities, test.counts, test.object_ids, None)
    assert reference_categories(model, unlabelled, None) is None
    with pytest.raises(InputError, match="reference"):
        gym.make(ENV_ID, perceiver=model, dataset=unlabelled, initial=["m1"], reward="accuracy", settings=RecognitionSettings(n_samples=K))
    env = gym.make(ENV_ID, perceiver=model, dataset=test, initial=["m1"], reward="accuracy", settings=RecognitionSettings(n_samples=K),
                   train_labels=full.labels)
    _, info = env.reset(seed=0, options={"object": 1})
    assert info["reference"] == ref[1]


def test_nothing_observed_at_the_start(small):
    try:
        env = make(small, initial=None)
    except InputError as exc:  # a Session that must start from an observation
        assert "initial" in str(exc)
        return
    obs, info = env.reset(seed=0, options={"object": 0})
    assert obs["taken"].sum() == 0 and info["history"] == []
    assert obs["posterior"].sum() == pytest.approx(1.0, abs=1e-9)


def test_costs_stop_and_repeats(small):
    env = make(small, costs={f"m{i}": float(i) for i in range(1, 21)}, cost_weight=0.5)
    _, info = env.reset(seed=2, options={"object": 3})
    assert info["stop_action"] == 20 and info["action_mask"][20] == 1
    _, r, term, _, info2 = env.step(2)  # m3, cost 3
    assert r == pytest.approx(info["kl"] - info2["kl"] - 1.5, abs=1e-12)
    kl = info2["kl"]
    _, r, term, _, info3 = env.step(2)  # again: nothing new, the cost is paid
    assert info3["repeated"] and r == pytest.approx(-1.5) and info3["kl"] == kl and info3["history"] == ["m3"]
    _, r, term, trunc, info4 = env.step(20)
    assert term and not trunc and r == 0.0 and info4["action"] == "stop"
    assert info4["spent"] == pytest.approx(6.0)
    with pytest.raises(InputError):
        env.step(1)  # the episode is over


def test_raw_observation(small):
    model, test = small
    env = make(small, observation="raw")
    obs, _ = env.reset(seed=0, options={"object": 7})
    np.testing.assert_array_equal(obs["counts"]["m1"], test.counts["m1"][7])
    assert obs["counts"]["m6"].sum() == 0
    obs, *_ = env.step(5)
    np.testing.assert_array_equal(obs["counts"]["m6"], test.counts["m6"][7])
    assert all(obs["counts"][m].sum() == 0 for m in model.modalities_ if m not in ("m1", "m6"))


def test_prediction_convention_of_ap_gym(small):
    env = make(small, prediction=True)
    base = env.unwrapped
    C1 = base.model.n_categories_ + 1
    assert isinstance(env.action_space, gym.spaces.Dict)
    assert env.action_space["action"] == gym.spaces.Discrete(20)
    assert env.action_space["prediction"].shape == (C1,)
    _, info = env.reset(seed=0, options={"object": 0})
    target = info["reference"]
    _, r, _, _, info = env.step({"action": 1, "prediction": np.zeros(C1)})
    # a blind (uniform) guess has normalised cross entropy 1
    assert info["prediction"]["loss"] == pytest.approx(1.0, abs=1e-12)
    assert info["prediction"]["target"] == target
    assert r == pytest.approx(info["base_reward"] - 1.0, abs=1e-12)
    sure = np.full(C1, -50.0)
    sure[target] = 50.0
    _, r, _, _, info = env.step({"action": 2, "prediction": sure})
    assert info["prediction"]["loss"] < 1e-12
    wrong = np.full(C1, 0.0)
    wrong[(target + 1) % C1] = 10.0
    _, r, _, _, info = env.step({"action": 3, "prediction": wrong})
    assert info["prediction"]["loss"] == pytest.approx(math.log(C1 - 1 + math.exp(10.0)) / math.log(C1), rel=1e-9)
    with pytest.raises(InputError):
        env.step(4)  # a bare int is not an ap-gym action


def test_greedy_policy_plays_the_sessions_suggestion(small):
    env = make(small, max_steps=2)
    pol = GreedyIGPolicy(env)
    obs, info = env.reset(seed=0, options={"object": 1})
    a = pol(obs, info)
    sug = pol.last_suggestion
    assert env.unwrapped.action_names[a] == sug.action
    assert sug.gains[sug.action].value == max(g.value for g in sug.gains.values())


def test_random_and_fixed_policies(small):
    env = make(small, costs={f"m{i}": 1.0 for i in range(1, 21)})
    obs, info = env.reset(seed=0, options={"object": 1})
    picks = [RandomPolicy(random_state=s)(obs, info) for s in range(40)]
    assert 0 not in picks and 20 not in picks  # never the taken action, never stop by default
    assert len(set(picks)) > 5
    assert RandomPolicy(random_state=3)(obs, info) == RandomPolicy(random_state=3)(obs, info)
    assert RandomPolicy(random_state=0, stop_probability=1.0)(obs, info) == 20
    pol = FixedOrderPolicy(env, ["m1", "m7", "m3"])
    assert pol(obs, info) == 6
    ret, steps, last = run_episode(env, pol, seed=0, options={"object": 1})
    assert last["history"] == ["m7", "m3"] and last["action"] == "stop" and steps == 3


def test_posterior_prediction_wrapper(small):
    env = make(small, prediction=True, max_steps=2)
    pol = PosteriorPrediction(RandomPolicy(random_state=0), env)
    obs, info = env.reset(seed=0, options={"object": 0})
    post = env.unwrapped.session.posterior  # the prediction is made from the belief before the step
    act = pol(obs, info)
    np.testing.assert_allclose(act["prediction"], np.log(np.maximum(post, 1e-12)))
    _, r, _, _, info = env.step(act)
    p = np.maximum(post, 1e-12)
    expected = -math.log(p[info["reference"]] / p.sum()) / math.log(post.shape[0])
    assert info["prediction"]["loss"] == pytest.approx(expected, rel=1e-9)
    ret, steps, info = run_episode(env, pol, seed=0, options={"object": 0})
    assert steps == 2


def test_fit_fixed_order_learns_the_best_first_action(small):
    from mhdp.envs import fit_fixed_order

    env = make(small)
    objects = [0, 3, 6]
    order = fit_fixed_order(env, objects, n_steps=2, seed=11)
    assert len(order) == 2 and len(set(order)) == 2 and "m1" not in order
    # the first entry is the single action of best mean reward, found by brute force
    means = {}
    for i, a in enumerate(env.unwrapped.action_names[1:], start=1):
        tot = 0.0
        for j in objects:
            env.reset(seed=11 + j, options={"object": j})
            tot += env.step(i)[1]
        means[a] = tot / len(objects)
    assert order[0] == max(means, key=means.get)
    assert fit_fixed_order(make(small, max_steps=1), objects, n_steps=2, seed=11) == order[:1]
