"""Diagnostics of the protocol: stopping rules replayed, adaptive Monte Carlo against fixed K, calibration.

* :func:`stopping_analysis` -- stopping rules replayed on greedy's runs (part of every
  :func:`mhdp.protocol.evaluate` result);
* :func:`compare_adaptive_mc` -- adaptive Monte Carlo against fixed K, decision by decision;
* :func:`information_calibration` -- each action's predicted information gain beside what it really told
  on held-out objects (``mhdp calibration``).
"""

from __future__ import annotations

import dataclasses
import time as _time

import numpy as np

from . import selection as _sel
from ._tasks import make_setup, object_caches
from ._validation import check_int, check_random_state, remaining_actions, spawn_seed
from .active import RecognitionSettings, as_perceiver
from .decision import AdaptiveMC
from .ensemble import ensemble_seeds
from .errors import InputError
from .labels import label_table
from .objectives import AdaptiveObjective

__all__ = ["stopping_analysis", "compare_adaptive_mc", "information_calibration"]


def stopping_analysis(entry: dict, kl_first_seed, acc_first_seed, costs=None, gain_thresholds=(0.01, 0.05, 0.1, 0.2, 0.5),
                      confidence_thresholds=(0.8, 0.9, 0.95, 0.99)) -> dict:
    """What stopping rules would have saved along greedy's runs, and what they would have given up.

    Greedy evaluates every remaining action at every step, so the rule
    "stop when the best remaining IG is below tau" and the rule "stop when
    the top category's probability exceeds p" can be replayed exactly on its
    recorded trajectory (first seed): the run stops at the first step where
    the rule fires, and its KL and accuracy are those of that step.

    Returns, per rule and threshold, the mean number of actions (and
    seconds, with costs) saved, the mean final KL, and the accuracy, beside
    those of running to the end.
    """
    gains = entry["gains"]
    posts = entry["posteriors"]
    seqs = entry["sequences"][: len(gains)]
    klo = np.asarray(kl_first_seed)
    acco = np.asarray(acc_first_seed)
    n = len(gains)
    if n == 0:
        return {}
    n_steps = klo.shape[1] - 1

    def replay(stop_at):
        steps = np.array([stop_at(j) for j in range(n)])
        saved = n_steps - steps
        res = {"actions_saved": float(saved.mean()), "kl": float(np.mean(klo[np.arange(n), steps])),
               "accuracy": float(np.mean(acco[np.arange(n), steps]))}
        if costs:
            res["seconds_saved"] = float(np.mean([sum(costs[a] for a in seqs[j][steps[j]:]) for j in range(n)]))
        return res

    def by_gain(tau):
        def stop_at(j):
            for step, g in enumerate(gains[j][:n_steps]):
                if g and max(g.values()) < tau:
                    return step
            return n_steps
        return stop_at

    def by_conf(p):
        def stop_at(j):
            for step in range(n_steps):
                if max(posts[j][step]) > p:
                    return step
            return n_steps
        return stop_at

    out = {"run_to_end": {"actions_saved": 0.0, "kl": float(klo[:, -1].mean()), "accuracy": float(acco[:, -1].mean())},
           "gain_below": {str(t): replay(by_gain(t)) for t in gain_thresholds},
           "confidence_above": {str(p): replay(by_conf(p)) for p in confidence_thresholds}}
    return out


def compare_adaptive_mc(perceiver, test, initial, methods=("greedy", "lazy"), mc: AdaptiveMC | None = None, *,
                        actions=None, settings: RecognitionSettings | None = None, objects=None, random_state=0,
                        progress: bool = False) -> dict:
    """Adaptive Monte Carlo against fixed K, decision by decision, on the states of the fixed-K runs.

    For every object, the fixed-K run of each method is replayed; at every
    step, from the same recognition (same posterior samples), the decision is
    taken again (a) with adaptive Monte Carlo and (b) with fixed K but a
    different stream of virtual observations, and (c) with fixed K on a new
    recognition chain (how often fixed K agrees with itself). Returns the
    shares of decisions that agree with the fixed-K choice, the regret of each
    choice against an independent K-sample scoring of every candidate, the IG
    evaluation time of each, and the samples used.

    ``perceiver`` is an :class:`~mhdp.active.ActivePerception`, or a model or
    an ensemble (a sequence of models, as for :func:`mhdp.protocol.evaluate`)
    from which one is built with ``actions`` and ``settings``: every decision
    is then the ensemble's (model ``c`` recognising from its own cache seeded
    ``ensemble_seeds(C, object_seed)[c]``) and the independent scoring is the
    mean of the models' gains. An ensemble of one model gives the single
    model's result.
    """
    ap = as_perceiver(perceiver, actions, settings)
    mc = mc or AdaptiveMC()
    rng = check_random_state(random_state)
    cand = remaining_actions(ap.actions, initial)
    idx = list(range(test.n_objects)) if objects is None else list(objects)
    seed = spawn_seed(rng)
    bar = None
    if progress:
        from ._progress import tqdm

        bar = tqdm(total=len(idx) * len(methods), desc="adaptive MC vs fixed K", leave=False, disable=None)
    out = {}
    try:
        for meth in methods:
            tally = _McTally()
            for j in idx:
                _compare_object(ap, test.observation(j), initial, cand, meth, mc, [seed, j], tally)
                if bar is not None:
                    bar.update(1)
            out[meth] = tally.summary()
    finally:
        if bar is not None:
            bar.close()
    return {"n_samples": ap.n_samples, "mc": dataclasses.asdict(mc), "initial": list(initial), "n_models": ap.n_models,
            "objects": [test.object_ids[j] for j in idx], **out}


@dataclasses.dataclass
class _McTally:
    decisions: int = 0
    same_as_fixed: int = 0
    fixed_rerun_same: int = 0
    fixed_new_chain_same: int = 0
    within_2se: int = 0
    regret_fixed: list = dataclasses.field(default_factory=list)
    regret_adaptive: list = dataclasses.field(default_factory=list)
    t_fixed: float = 0.0
    t_adaptive: float = 0.0
    t_recognition: float = 0.0
    samples: list = dataclasses.field(default_factory=list)

    def summary(self) -> dict:
        n = max(self.decisions, 1)
        return {"decisions": self.decisions, "share_same_as_fixed": self.same_as_fixed / n,
                "share_fixed_rerun_same": self.fixed_rerun_same / n, "share_fixed_new_chain_same": self.fixed_new_chain_same / n,
                "regret_fixed": float(np.mean(self.regret_fixed)) if self.regret_fixed else 0.0,
                "regret_adaptive": float(np.mean(self.regret_adaptive)) if self.regret_adaptive else 0.0,
                "share_adaptive_within_2se_of_best": self.within_2se / n,
                "ig_seconds_fixed": self.t_fixed, "ig_seconds_adaptive": self.t_adaptive,
                "time_ratio": self.t_adaptive / max(self.t_fixed, 1e-12), "recognition_seconds": self.t_recognition,
                "mean_samples_per_evaluation": float(np.mean(self.samples)) if self.samples else 0.0}


def _compare_object(ap, full_obs, initial, cand, meth, mc, seed, tally: _McTally) -> None:
    C = ap.n_models
    object_seed = int(np.random.SeedSequence(seed).generate_state(1)[0])
    caches = object_caches(ap, full_obs, object_seed)
    method = "greedy" if meth == "greedy" else "lazy"
    remaining = list(cand)

    def streams(*tag):
        """One generator per model: the single model's stream for model 0, so an ensemble of one is that model."""
        return [np.random.default_rng([*seed, *tag] + ([c] if c else [])) for c in range(C)]

    for step in range(len(cand) - 1):  # the last action is no decision
        key = frozenset(initial) | frozenset(m for a in cand if a not in remaining for m in ap.actions[a])
        t0 = _time.perf_counter()
        for cache in caches:
            cache(key)
        tally.t_recognition += _time.perf_counter() - t0

        def decide(tag, mc_=None, with_caches=caches):
            obj = AdaptiveObjective(ap, key, None, candidates=remaining, random_state=streams(step, tag), mc=mc_,
                                    cache=with_caches)
            t1 = _time.perf_counter()
            res = _sel.select(obj, method, _sel.StopRule(budget=1), evaluate_last=True)
            return res.sequence[0], _time.perf_counter() - t1, obj.samples_used

        ref, dt, _ = decide(1)
        tally.t_fixed += dt
        again, _, _ = decide(2)
        # fixed K with new recognition chains: how much the chains alone move the decision
        fresh_seed = int(np.random.SeedSequence([*seed, step, 4]).generate_state(1)[0])
        fresh = [k.rechain(s) for k, s in zip(caches, ensemble_seeds(C, fresh_seed))]
        tally.fixed_new_chain_same += decide(5, with_caches=fresh)[0] == ref
        choice, dt, used = decide(3, mc)
        tally.t_adaptive += dt
        tally.samples.extend(used)
        tally.fixed_rerun_same += again == ref
        tally.same_as_fixed += choice == ref
        # near-ties: an independent K-sample evaluation of every candidate (the mean over the models) scores both
        rrs = streams(step, 6)
        vals = {}
        for a in remaining:
            ests = [m.set_gain(k(key), [a], random_state=r) for m, k, r in zip(ap.members, caches, rrs)]
            vals[a] = (float(np.mean([e.value for e in ests])), float(np.sqrt(sum(e.stderr ** 2 for e in ests))) / C)
        best = max(v for v, _ in vals.values())
        tally.regret_fixed.append(best - vals[ref][0])
        tally.regret_adaptive.append(best - vals[choice][0])
        tally.within_2se += (best - vals[choice][0]) <= 2 * vals[choice][1]
        tally.decisions += 1
        remaining.remove(ref)


# ---------------------------------------------------------------------------
# Calibration of the information gain on held-out objects
# ---------------------------------------------------------------------------


def information_calibration(perceiver, test, initial, *, actions=None, settings: RecognitionSettings | None = None,
                            objects=None, random_state=0, progress: bool = False, workers: int | None = 1,
                            backend: str = "processes", ray_address: str | None = None, threads: int | None = None) -> dict:
    """Each action's predicted information gain beside what it really told, on objects the model has not seen.

    For every test object, recognised from the ``initial`` modalities, and
    every other action ``a`` whose modalities the object has: the predicted
    gain IG(a) (the estimate decisions use) and the information really
    gained, KL(P(k | initial, a) || P(k | initial)) -- the information gain is
    the expected value of that KL under the model, so on objects that follow
    the model the two agree on average (``ratio`` near 1); above 1 the model
    under-predicts what the action tells, below 1 it over-predicts. With
    ``target="labels"`` both are about the label (the label posterior's KL).
    With labels on both sides (``model.training_labels_`` and ``test.labels``)
    also the label-posterior accuracy before and after each action. Every
    action sees the same recognition from ``initial`` (one
    :class:`~mhdp.active.RecognitionCache` per object, seeded as
    :func:`mhdp.protocol.evaluate` seeds the object: one seed ``s`` drawn from
    ``random_state``, object ``j`` (its index in ``test``) gets ``s + j``; the
    gain of the ``i``-th candidate action is estimated with
    ``default_rng([s + j, i])``). Each object is one task
    (:func:`mhdp._tasks.calibration_task`), so the result is bit for bit the
    same whatever ``workers`` and ``backend``, and whatever ``objects`` holds
    beside an object.

    Parameters
    ----------
    perceiver : ActivePerception or MHDP
        One model's perceiver, or the model (built with ``actions`` and ``settings``).
    test : Dataset
        Held-out objects with the modalities to compare.
    initial : sequence of str
        The modalities observed first.
    actions, settings
        As for :class:`~mhdp.active.ActivePerception` (``settings.target`` says what the gain is about).
    objects : sequence of int, optional
        Test objects to use (default all).
    random_state : None, int or numpy.random.Generator
    progress : bool
    workers, backend, ray_address, threads
        Where the objects run, as for :func:`mhdp.protocol.evaluate` (default: in this process).

    Returns
    -------
    dict
        ``actions``: per action ``n`` (objects), ``predicted`` and
        ``realised`` (means, with standard errors ``predicted_se``,
        ``realised_se``), ``ratio`` (realised / predicted) and, with labels,
        ``accuracy_after``; ``accuracy_before``; ``top_agreement`` (the share
        of objects with two or more actions for which the action with the
        highest predicted gain also told the most); ``initial``, ``target``,
        ``objects``.
    """
    from . import _parallel as _par

    perc = as_perceiver(perceiver, actions, settings)
    if perc.n_models != 1:
        raise InputError(f"information_calibration takes one model, got an ensemble of {perc.n_models}")
    setup = make_setup(perc, test, initial, ("random",), {"costs": None})
    ap, initial, cand = perc.members[0], setup.initial, setup.cand
    model, target = ap.model, ap.target
    rng = check_random_state(random_state)
    idx = list(range(test.n_objects)) if objects is None else [check_int("object", j, minimum=0, maximum=test.n_objects - 1)
                                                               for j in objects]
    workers, backend, threads = _par.check_execution(workers, backend, threads)
    labelled = all(lab is not None and np.any(np.asarray(lab) >= 0)  # all -1: no labels
                   for lab in (getattr(model, "training_labels_", None), test.labels))
    table = (ap.label_table if ap.label_table is not None else label_table(model)) if (labelled or target == "labels") else None
    setup.options["label_table"] = None if table is None else {"labels": table.labels.tolist(), "prob": table.prob.tolist()}
    base = spawn_seed(rng)
    counts = {m: test.counts[m][idx] for m in test.modalities}  # the objects' rows, as arrays
    tasks = [(oi, oi, int(test.labels[j]) if labelled else -1, base + j) for oi, j in enumerate(idx)]
    bar = None
    if progress:
        from ._progress import tqdm

        bar = tqdm(total=len(idx), desc="information gain vs realised", leave=False, disable=None)

    def tick(_res):
        if bar is not None:
            bar.update(1)

    try:
        results = _par.execute("calibration", setup, dict(setup.options), perc.models, counts, tasks, workers=workers,
                               backend=backend, threads=threads, ray_address=ray_address, on_result=tick)
    except _par._TaskError as exc:
        raise InputError(f"test object {test.object_ids[idx[exc.row]]!r}: {exc.message}") from None
    finally:
        if bar is not None:
            bar.close()
    pred = {a: [] for a in cand}
    real = {a: [] for a in cand}
    right = {a: [] for a in cand}
    before, top = [], []
    for res in results:  # in the objects' order, as a serial run appends them
        obj = res["object"]
        if obj is None:  # the object lacks an initial modality
            continue
        if obj["before"] is not None:
            before.append(obj["before"])
        gains = obj["actions"]
        for a, (g, k, ok) in gains.items():
            pred[a].append(g)
            real[a].append(k)
            if ok is not None:
                right[a].append(ok)
        if len(gains) >= 2:
            top.append(float(max(gains, key=lambda a: gains[a][0]) == max(gains, key=lambda a: gains[a][1])))

    def mean_se(v):
        v = np.asarray(v, dtype=np.float64)
        if v.size == 0:
            return None, None
        return float(v.mean()), (float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else None)

    out = {}
    for a in cand:
        p, pse = mean_se(pred[a])
        r, rse = mean_se(real[a])
        out[a] = {"n": len(pred[a]), "predicted": p, "predicted_se": pse, "realised": r, "realised_se": rse,
                  "ratio": (r / p) if p else None, "accuracy_after": mean_se(right[a])[0]}
    return {"initial": list(initial), "target": target, "objects": [test.object_ids[j] for j in idx], "actions": out,
            "accuracy_before": mean_se(before)[0], "top_agreement": mean_se(top)[0]}
