"""``mhdp report``: pictures of one's own model, and a Markdown page linking them.

:func:`report` writes a folder holding ``report.md`` and PNG figures:

- ``categories_labels.png``: the training objects' categories against their labels (when the model has labels);
- with a test set: ``information_gain.png``, the IG of each action for one test object from the observed
  modalities (what ``mhdp plan`` computes for it, same seed); ``calibration.png``, each action's predicted IG
  against what it really told (:func:`mhdp.diagnostics.information_calibration`); ``curves.png``, the KL to
  the full-information posterior after each action of greedy and random selection
  (:func:`mhdp.protocol.evaluate`), with accuracy when a reference exists.

Everything is computed first; the folder is then written whole into a temporary sibling and renamed, so it
is there complete or not at all.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ._validation import printable
from .errors import InputError
from .util import check_output_folder

__all__ = ["report"]




def _num(x, fmt="{:.3f}") -> str:
    return "-" if x is None else fmt.format(x)


def _cell(text) -> str:
    """Text for a Markdown table cell (no control characters, no column breaks)."""
    return printable(text).replace("|", "\\|")


def report(model, out, test=None, *, initial=None, obj=None, settings=None, methods=("greedy", "random"),
           random_state: int = 0, progress: bool = False, model_name: str = "the model") -> dict:
    """Write the folder ``out`` (new, or empty) with ``report.md`` and its figures; return what it holds.

    Parameters
    ----------
    model : MHDP
    out : path
        The folder to create (it must not exist, or be empty).
    test : Dataset, optional
        Held-out objects: with it, the information gain, calibration and selection figures.
    initial : sequence of str, optional
        The modalities observed first (default: the model's first modality).
    obj : str, optional
        The test object whose information gain is drawn (default: the first with the ``initial`` modalities).
    settings : RecognitionSettings, optional
    random_state : int
        The seed of every recognition (the same seed gives the same figures and numbers).

    Returns
    -------
    dict
        ``folder``, ``page`` (report.md), ``figures`` (name -> file) and the numbers drawn.
    """
    from . import plots
    from .active import RecognitionSettings

    out = check_output_folder(out)
    settings = settings if settings is not None else RecognitionSettings()
    initial = list(initial) if initial is not None else [model.modalities_[0]]
    unknown = [m for m in initial if m not in model.dims_]
    if unknown:
        raise InputError(f"--observed: unknown modality {unknown[0]!r}; the model has {', '.join(model.modalities_)}")
    doc = {"categories": model.n_categories_, "training_objects": len(model.object_ids_)}
    lines = [f"# Report on {_cell(model_name)}", "",
             f"{model.n_categories_} categories over {len(model.object_ids_)} training objects; modalities "
             + ", ".join(f"{_cell(m)} ({model.dims_[m]} bins)" for m in model.modalities_) + ".", ""]
    figures = {}  # file name -> a function drawing it at a path
    # the training objects' categories against their labels
    labels = model.training_labels_
    lines += ["## Categories against labels", ""]
    if labels is not None and np.any(np.asarray(labels) >= 0):
        labels = np.asarray(labels)
        keep = labels >= 0
        values = np.unique(labels[keep])
        counts = np.zeros((model.n_categories_, len(values)), dtype=np.int64)
        col = {int(v): i for i, v in enumerate(values)}
        for k, lab in zip(model.training_argmax_[keep], labels[keep]):
            counts[int(k), col[int(lab)]] += 1
        doc["categories_labels"] = {"labels": values.tolist(), "counts": counts.tolist()}
        figures["categories_labels.png"] = lambda p: plots.confusion(counts, list(range(model.n_categories_)),
                                                                     values.tolist(), p)
        unlabelled = int((~keep).sum())
        lines += ["Each training object counted once, in its category (rows) and under its label (columns)"
                  + (f"; {unlabelled} without a label left out." if unlabelled else "."), "",
                  "![categories against labels](categories_labels.png)", ""]
    else:
        lines += ["The training data has no labels (no labels.csv, or every label -1).", ""]
    if test is not None:
        lines += _test_part(model, test, initial, obj, settings, methods, random_state, progress, doc, figures)
    else:
        lines += ["Give a test set (`mhdp report MODEL TEST`) for the information gain, calibration and selection "
                  "figures.", ""]
    page = "\n".join(lines).rstrip() + "\n"
    # written whole: a temporary sibling folder, renamed
    parent = out.parent if str(out.parent) else Path(".")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror}") from None
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        for name, draw in figures.items():
            draw(tmp / name)
        (tmp / "report.md").write_text(page, encoding="utf-8")
        if out.exists():
            out.rmdir()
        os.rename(tmp, out)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {out}: {exc.strerror or exc}") from None
        raise
    doc.update(folder=str(out), page=str(out / "report.md"), figures={n: str(out / n) for n in figures})
    return doc


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _test_part(model, test, initial, obj, settings, methods, seed, progress, doc, figures) -> list:
    from . import plots
    from .active import ActivePerception
    from .diagnostics import information_calibration
    from .protocol import ACCURACY_RULES, evaluate, reference_categories
    from .selection import StopRule
    from .session import plan

    lines = []
    ap = ActivePerception(model, settings=settings)
    # the information gain of each action for one test object
    if obj is None:
        js = [j for j in range(test.n_objects) if all(m in test.observed_modalities(j) for m in initial)]
        if not js:
            raise InputError(f"no test object has the modalities {', '.join(initial)}")
        j = js[0]
    else:
        if obj not in test.object_ids:
            raise InputError(f"--object: no test object {printable(obj)!r}")
        j = test.object_ids.index(obj)
        missing = [m for m in initial if m not in test.observed_modalities(j)]
        if missing:
            raise InputError(f"--object: test object {printable(obj)!r} has no {missing[0]!r} histogram")
    name = test.object_ids[j]
    obs = {m: test.counts[m][j] for m in initial}
    res, single, rec = plan(ap, obs, StopRule(budget=1), method="lazy", random_state=seed)
    gains = {a: e.value for a, e in single.items()}
    doc["information_gain"] = {"object": name, "observed": list(initial),
                               "gains": {a: {"value": e.value, "stderr": e.stderr} for a, e in single.items()}}
    figures["information_gain.png"] = lambda p: plots.ig_bars(
        gains, p, stderr={a: e.stderr for a, e in single.items()},
        title=f"IG of each action for {printable(name)} (from {'+'.join(initial)})")
    lines += [f"## Information gain of each action for test object {_cell(name)}", "",
              f"Observed: {_cell('+'.join(initial))}; the next action by lazy greedy: "
              f"{_cell(res.sequence[0]) if res.sequence else '-'} (as `mhdp plan` with the same seed).", "",
              "![information gain](information_gain.png)", "",
              "| action | IG (nats) | standard error |", "|---|---|---|"]
    lines += [f"| {_cell(a)} | {e.value:.4f} | {e.stderr:.4f} |" for a, e in sorted(single.items(), key=lambda kv: -kv[1].value)]
    lines.append("")
    # calibration: predicted against realised
    cal = information_calibration(ap, test, initial, random_state=seed, progress=progress)
    doc["calibration"] = cal
    acts = cal["actions"]
    figures["calibration.png"] = lambda p: plots.calibration(
        {a: v["predicted"] for a, v in acts.items()}, {a: v["realised"] for a, v in acts.items()}, p,
        predicted_se={a: v["predicted_se"] for a, v in acts.items()}, realised_se={a: v["realised_se"] for a, v in acts.items()})
    n_objects = len(cal["objects"])
    lines += ["## Calibration: predicted information gain against what each action told", "",
              f"On {n_objects} test object{'' if n_objects == 1 else 's'}, from {_cell('+'.join(initial))}: the mean "
              "predicted IG of each action against the mean KL of the posterior after it from the posterior before. "
              "Points under the diagonal: the model over-predicts what the action tells.", "",
              "![calibration](calibration.png)", "",
              "| action | objects | predicted | realised | ratio |", "|---|---|---|---|---|"]
    lines += [f"| {_cell(a)} | {v['n']} | {_num(v['predicted'])} | {_num(v['realised'])} | {_num(v['ratio'], '{:.2f}')} |"
              for a, v in acts.items()]
    lines.append("")
    # greedy and random selection
    try:
        reference_categories(model, test, "auto")
        reference, scored = "auto", True
    except InputError:  # no labels and no twins: KL only
        reference, scored = np.full(test.n_objects, -1, dtype=np.int64), False
    ev = evaluate(ap, test, initial, list(methods), random_state=seed, reference=reference, progress=progress)
    kl = {m: ev[m].kl for m in ev.methods}
    acc = {m: ev[m].accuracy for m in ev.methods}
    doc["selection"] = {"kl": kl, "accuracy": acc if scored else None, "reference": ev.reference_rule if scored else None}

    def curves(p):
        return plots.kl_curves(kl, p, title=f"KL to the full-information posterior, from {'+'.join(initial)}",
                               xlabel="actions taken")

    figures["curves.png"] = curves
    steps = len(next(iter(kl.values())))
    lines += ["## Greedy and random selection", "",
              f"The mean KL to the posterior with every modality observed, after each action "
              f"({', '.join(ev.methods)}, {len(ev.objects)} test objects).", "", "![selection curves](curves.png)", "",
              "| method | " + " | ".join(f"KL@{s}" for s in range(steps)) + (" | acc@0 | acc@end |" if scored else " |"),
              "|---|" + "---|" * (steps + (2 if scored else 0))]
    for m in ev.methods:
        tail = f" | {acc[m][0]:.2f} | {acc[m][-1]:.2f} |" if scored else " |"
        lines.append(f"| {m} | " + " | ".join(f"{v:.3f}" for v in kl[m]) + tail)
    if scored:
        lines += ["", f"Accuracy: {ACCURACY_RULES.get(ev.reference_rule, ev.reference_rule)}."]
    lines.append("")
    return lines
