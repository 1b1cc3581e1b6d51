"""Episode returns of greedy IG, random and a learned fixed order on ``mhdp/ActivePerception-v0``.

Run ``python bench/bench_gym.py [--seed S] [--steps N] [--reward kl|accuracy]``
(needs ``pip install -e '.[gym]'``). It draws the paper's synthetic recipe
(Experiment 2: 14 pure + 7 mixed classes, 20 modalities) with
``--objects-per-class`` objects per class, fits the MHDP on the first half
of each class and plays one episode per held-out object (reference category:
the category holding most training objects of the object's class). Each
episode starts from modality m1 (nearly uniform in every class: little
information) and is truncated after ``--steps`` actions, so the KL return is
the decrease of KL(P(k | all) || P(k | observed)) those actions bought.

Policies, each episode reset with the same seed (same belief chains, a
paired comparison):

* ``greedy``: the session's suggestion (highest expected IG);
* ``random``: uniform among the actions not taken;
* ``fixed``: one fixed order of actions learned greedily on the training
  objects' episodes (:func:`mhdp.envs.fit_fixed_order`), a simple learned
  open-loop baseline (skip with ``--no-fixed``).

Prints per policy the mean return +- sd over test objects, the ratio of the
mean to random's, the final accuracy (argmax = reference) and the time per
episode.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

try:
    import mhdp  # noqa: F401
except ImportError:  # running from a source checkout
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import numpy as np

try:
    import gymnasium as gym
except ImportError:
    sys.exit("bench_gym needs gymnasium: pip install -e '.[gym]'")

import mhdp.envs  # noqa: F401  (registers the environment)
from mhdp.active import RecognitionSettings  # noqa: E402
from mhdp.datasets import synthetic
from mhdp.envs import ENV_ID, FixedOrderPolicy, GreedyIGPolicy, RandomPolicy, fit_fixed_order, run_episode
from mhdp.model import MHDP


def split(data, per_class):
    """First half of each class for training, the rest for testing."""
    train, test = [], []
    for c in np.unique(data.labels):
        idx = np.flatnonzero(data.labels == c)
        train.extend(idx[: per_class // 2])
        test.extend(idx[per_class // 2:])
    return data.subset(objects=sorted(train)), data.subset(objects=sorted(test))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="seed of the data, the fit and the episodes")
    ap.add_argument("--steps", type=int, default=3, help="actions per episode (truncation)")
    ap.add_argument("--reward", choices=("kl", "accuracy"), default="kl")
    ap.add_argument("--samples", type=int, default=1000, help="posterior samples per recognition / IG estimate")
    ap.add_argument("--objects-per-class", type=int, default=6, help="half for training, half for testing")
    ap.add_argument("--n-iter", type=int, default=100, help="Gibbs sweeps of the fit")
    ap.add_argument("--no-fixed", action="store_true", help="skip learning the fixed-order baseline")
    args = ap.parse_args(argv)

    data = synthetic(objects_per_class=args.objects_per_class, random_state=args.seed)
    train, test = split(data, args.objects_per_class)
    t0 = time.perf_counter()
    model = MHDP(n_iter=args.n_iter, random_state=args.seed).fit(train)
    print(f"synthetic recipe, seed {args.seed}: {train.n_objects} training / {test.n_objects} test objects, "
          f"{model.n_categories_} categories, fit {time.perf_counter() - t0:.1f} s")
    kw = dict(perceiver=model, initial=["m1"], reward=args.reward, settings=RecognitionSettings(n_samples=args.samples),
              max_steps=args.steps)
    env = gym.make(ENV_ID, dataset=test, train_labels=train.labels, **kw)
    policies = {"greedy": GreedyIGPolicy(env), "random": RandomPolicy(random_state=args.seed)}
    if not args.no_fixed:
        t0 = time.perf_counter()
        learn_env = gym.make(ENV_ID, dataset=train, **kw)  # training objects: reference = their own category
        order = fit_fixed_order(learn_env, range(train.n_objects), n_steps=args.steps, seed=10_000 * (args.seed + 1))
        print(f"fixed order learned on the training objects: {order} ({time.perf_counter() - t0:.1f} s)")
        policies["fixed"] = FixedOrderPolicy(env, order)
    print(f"{test.n_objects} test episodes from m1, {args.steps} actions each, reward {args.reward!r}, "
          f"K = {args.samples}")
    results = {}
    for name, pol in policies.items():
        rets, correct = [], []
        t0 = time.perf_counter()
        for j in range(test.n_objects):
            ret, _, info = run_episode(env, pol, seed=1000 * args.seed + j, options={"object": j})
            rets.append(ret)
            correct.append(bool(info["correct"]))
        dt = (time.perf_counter() - t0) / test.n_objects
        results[name] = (np.asarray(rets), np.mean(correct), dt)
    base = results["random"][0].mean()
    print(f"{'policy':8s} {'return mean +- sd':>20s} {'/ random':>9s} {'accuracy':>9s} {'ms/episode':>11s}")
    for name, (r, acc, dt) in results.items():
        ratio = r.mean() / base if base != 0 else float("nan")
        print(f"{name:8s} {r.mean():10.3f} +- {r.std(ddof=1):6.3f} {ratio:9.2f} {acc:9.3f} {1000 * dt:11.0f}")
    g, rnd = results["greedy"][0], results["random"][0]
    d = g - rnd
    print(f"greedy - random, paired over objects: {d.mean():.3f} +- {d.std(ddof=1) / np.sqrt(d.size):.3f} (se)")


if __name__ == "__main__":
    main()
