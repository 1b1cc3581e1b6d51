"""The first action from nothing observed (issue 22 item 4): greedy against random after one action, from the prior.

For each labelled benchmark (held-out half) and fit seed: fit the default MHDP on the training objects, then run the
simulated protocol from nothing observed (``evaluate(model, test, [], ...)``) and print the label accuracy (the
category-majority reference) before any action and after one, and the KL to the full-information posterior after
one, for greedy and random.

    PYTHONPATH=src:bench python bench/bench_first_action.py [--bench wine,cancer] [--seeds 0,1] [--samples 1000]
"""
import argparse
import time

from realdata import BUILDERS

from mhdp import MHDP, RecognitionSettings
from mhdp.protocol import evaluate


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bench", default="wine,cancer")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--n-iter", type=int, default=100)
    a = p.parse_args(argv)
    print("benchmark  seed  acc@0  greedy@1  random@1  KL@1 greedy  KL@1 random  seconds")
    for name in a.bench.split(","):
        b = BUILDERS[name](part="heldout")
        for seed in map(int, a.seeds.split(",")):
            t = time.perf_counter()
            model = MHDP(n_iter=a.n_iter, random_state=seed).fit(b.train)
            res = evaluate(model, b.test, [], ["greedy", "random"], settings=RecognitionSettings(n_samples=a.samples),
                           reference="labels", random_state=seed)
            g, r = res["greedy"], res["random"]
            print(f"{name:<9s} {seed:5d}  {g.accuracy[0]:.3f}  {g.accuracy[1]:8.3f}  {r.accuracy[1]:8.3f}  "
                  f"{g.kl[1]:11.3f}  {r.kl[1]:11.3f}  {time.perf_counter() - t:7.1f}")


if __name__ == "__main__":
    main()
