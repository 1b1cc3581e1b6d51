"""Figures of the paper's experiments, drawn from plain result data (matplotlib, no display needed)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .util import atomic_write_bytes

__all__ = [
    "posterior_map",
    "kl_curves",
    "first_action_panels",
    "kl_boxplot",
    "posterior_steps",
    "ig_steps",
    "ig_sd_vs_k",
    "confusion",
    "ig_bars",
    "calibration",
]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    """Render ``fig`` to PNG in memory, write it atomically (:func:`mhdp.util.atomic_write_bytes`), always close it."""
    try:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        return atomic_write_bytes(path, buf.getvalue())
    finally:
        _plt().close(fig)


def posterior_map(post, path, title="Categorisation: P(k | X_j)", object_labels=None):
    """Objects x categories heat map of the training posteriors (paper figures 4 and 13)."""
    plt = _plt()
    post = np.asarray(post)
    fig, ax = plt.subplots(figsize=(max(4, 0.35 * post.shape[1] + 2), max(3, 0.22 * post.shape[0] + 1)))
    im = ax.imshow(post, aspect="auto", cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    ax.set_xlabel("category")
    ax.set_ylabel("object")
    ax.set_xticks(range(post.shape[1]))
    if object_labels is not None and len(object_labels) <= 70:
        ax.set_yticks(range(len(object_labels)))
        ax.set_yticklabels(object_labels, fontsize=6)
    fig.colorbar(im, ax=ax, fraction=0.04)
    ax.set_title(title)
    return _save(fig, path)


def kl_curves(curves: Mapping[str, Sequence[float]], path, title="KL divergence from the final state", xlabel="step", sd=None):
    """Mean KL to the full-information posterior per step, one line per method (figures 9 and 14)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    styles = {"greedy": ("C0", "-", "o"), "lazy": ("C1", "--", "x"), "random": ("C2", ":", "s"), "best": ("C3", "-.", "^"),
              "worst": ("C4", "-.", "v"), "average": ("C5", ":", "d")}
    for name, y in curves.items():
        c, ls, mk = styles.get(name, (None, "-", "."))
        y = np.asarray(y, dtype=float)
        ax.plot(np.arange(len(y)), y, color=c, linestyle=ls, marker=mk, markersize=4, label=name)
        if sd is not None and sd.get(name) is not None:
            s = np.asarray(sd[name], dtype=float)
            ax.fill_between(np.arange(len(y)), y - s, y + s, color=c, alpha=0.12)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("KL(P(k|X^M) || P(k|X^observed)) [nats]")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def first_action_panels(kl_initial, ig, kl_after, actions, path, object_labels=None):
    """Figure 5: per object, KL of the initial state, IG of each action, KL after each action."""
    plt = _plt()
    kl_initial = np.asarray(kl_initial)
    ig = np.asarray(ig)
    kl_after = np.asarray(kl_after)
    J = kl_initial.shape[0]
    x = np.arange(J)
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    axes[0].bar(x, kl_initial, color="0.4")
    axes[0].set_ylabel("KL, v only")
    w = 0.8 / len(actions)
    for i, a in enumerate(actions):
        axes[1].bar(x + (i - (len(actions) - 1) / 2) * w, ig[:, i], width=w, label=a)
        axes[2].bar(x + (i - (len(actions) - 1) / 2) * w, kl_after[:, i], width=w, label=a)
    axes[1].set_ylabel("IG [nats]")
    axes[2].set_ylabel("KL after action")
    axes[1].legend(ncol=len(actions), fontsize=8)
    axes[2].set_xticks(x)
    axes[2].set_xticklabels(object_labels if object_labels is not None else [str(j + 1) for j in x], rotation=90, fontsize=7)
    fig.suptitle("First action after vision: KL before, IG of each action, KL after")
    return _save(fig, path)


def kl_boxplot(groups: Mapping[str, Sequence[float]], path, title="KL to the final state after one action"):
    """Figure 6: box plot of KL after the IG.min, IG.mid and IG.max action."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 4))
    names = list(groups)
    ax.boxplot([np.asarray(groups[n], dtype=float) for n in names])
    ax.set_xticks(range(1, len(names) + 1))
    ax.set_xticklabels(names)
    ax.set_ylabel("KL [nats]")
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def posterior_steps(rows: Mapping[str, Sequence[Sequence[float]]], path, title="Posterior after each action"):
    """Figures 7, 8, 11 and 15: one bar chart of P(k | ...) per labelled state (or per method, stacked rows)."""
    plt = _plt()
    names = list(rows)
    fig, axes = plt.subplots(len(names), 1, figsize=(6, 1.4 * len(names) + 0.8), sharex=True, squeeze=False)
    for ax, n in zip(axes[:, 0], names):
        p = np.asarray(rows[n], dtype=float)
        if p.ndim == 1:
            ax.bar(np.arange(p.shape[0]), p, color="C0")
            ax.set_ylim(0, 1)
            ax.set_ylabel(n, rotation=0, ha="right", fontsize=8)
        else:  # steps x categories: image
            ax.imshow(p.T, aspect="auto", cmap="Blues", vmin=0, vmax=1, interpolation="nearest", origin="lower")
            ax.set_ylabel(f"{n}\ncategory", fontsize=8)
    axes[-1, 0].set_xlabel("category" if np.asarray(rows[names[-1]]).ndim == 1 else "step")
    fig.suptitle(title)
    return _save(fig, path)


def ig_steps(gains: Sequence[Mapping[str, float]], actions: Sequence[str], path, title="IG of each action per step"):
    """Figure 10: IG of each action at each greedy step (0 once the action has been taken)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    n = len(gains)
    w = 0.8 / max(1, len(actions))
    for i, a in enumerate(actions):
        y = [g.get(a, 0.0) for g in gains]
        ax.bar(np.arange(n) + (i - (len(actions) - 1) / 2) * w, y, width=w, label=a)
    ax.set_xticks(range(n))
    ax.set_xlabel("step")
    ax.set_ylabel("IG [nats]")
    ax.legend()
    ax.set_title(title)
    return _save(fig, path)


def ig_sd_vs_k(ks, sds: Mapping[str, Sequence[float]], path, title="SD of the IG estimate against K", stderr=None):
    """Figure 12: standard deviation of repeated IG estimates against the number of samples K."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for i, (a, y) in enumerate(sds.items()):
        ax.plot(ks, y, marker="o", color=f"C{i}", label=f"{a}: SD of repeats")
        if stderr is not None and a in stderr:
            ax.plot(ks, stderr[a], marker="x", linestyle="--", color=f"C{i}", label=f"{a}: mean reported stderr")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("K")
    ax.set_ylabel("SD [nats]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    return _save(fig, path)


def confusion(counts, rows: Sequence, cols: Sequence, path, title="Training objects: category against label",
              xlabel="label", ylabel="category"):
    """A table of counts (rows x columns) as a heat map with the counts written in the cells."""
    plt = _plt()
    counts = np.asarray(counts)
    fig, ax = plt.subplots(figsize=(max(4, 0.45 * len(cols) + 2), max(3, 0.35 * len(rows) + 1.5)))
    im = ax.imshow(counts, aspect="auto", cmap="Blues", interpolation="nearest", vmin=0)
    ax.set_xticks(range(len(cols)))
    ax.set_xticklabels([str(c) for c in cols], fontsize=7, rotation=90 if len(cols) > 12 else 0)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([str(r) for r in rows], fontsize=7)
    if counts.size <= 900:
        top = counts.max() if counts.size else 0
        for (i, j), v in np.ndenumerate(counts):
            if v:
                ax.text(j, i, str(int(v)), ha="center", va="center", fontsize=6,
                        color="white" if v > 0.6 * top else "black")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    fig.colorbar(im, ax=ax, fraction=0.04)
    ax.set_title(title)
    return _save(fig, path)


def ig_bars(values: Mapping[str, float], path, stderr: Mapping[str, float] | None = None,
            title="Information gain of each action"):
    """One bar per action (highest first), with +-1 standard error."""
    plt = _plt()
    names = sorted(values, key=lambda a: -values[a])
    fig, ax = plt.subplots(figsize=(max(4, 0.5 * len(names) + 2), 3.5))
    err = None if stderr is None else [stderr.get(a, 0.0) for a in names]
    ax.bar(range(len(names)), [values[a] for a in names], yerr=err, color="C0", capsize=3)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=90 if len(names) > 10 else 0)
    ax.set_ylabel("IG [nats]")
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def calibration(predicted: Mapping[str, float], realised: Mapping[str, float], path,
                predicted_se: Mapping[str, float] | None = None, realised_se: Mapping[str, float] | None = None,
                title="Predicted information gain against what each action told"):
    """Per action: mean predicted IG (x) against mean realised KL (y), with the diagonal."""
    plt = _plt()
    names = [a for a in predicted if predicted[a] is not None and realised.get(a) is not None]
    x = np.array([predicted[a] for a in names], dtype=float)
    y = np.array([realised[a] for a in names], dtype=float)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    xe = None if predicted_se is None else [predicted_se.get(a) or 0.0 for a in names]
    ye = None if realised_se is None else [realised_se.get(a) or 0.0 for a in names]
    ax.errorbar(x, y, xerr=xe, yerr=ye, fmt="o", color="C0", capsize=3)
    for a, xi, yi in zip(names, x, y):
        ax.annotate(a, (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    top = float(max(x.max() if x.size else 1.0, y.max() if y.size else 1.0, 1e-9)) * 1.1
    ax.plot([0, top], [0, top], color="grey", linestyle=":", label="realised = predicted")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("predicted IG [nats]")
    ax.set_ylabel("realised KL [nats]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)
