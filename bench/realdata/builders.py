"""Builders of labelled multimodal benchmarks (mhdp.data.Dataset train / test splits).

Every builder is deterministic: a fixed seed draws two disjoint parts of the objects,
``part="tune"`` (the part settings were chosen on) and ``part="heldout"`` (looked at only
to confirm), each split per class into training and test objects.

- ``digits``: scikit-learn's bundled 8x8 digits (1,797 images, 10 classes). Views:
  ``rows`` (row sums, 8 bins, weak), ``cols`` (column sums, 8 bins), ``blur`` (2x2 pooled
  4x4 image, 16 bins), ``pix`` (the 64 pixel intensities x 20: ~6,000 features per object,
  the "dense" modality, 20-40x the others).
- ``mfeat``: UCI "multiple features" handwritten digits (2,000 objects, 10 classes), read
  from the CSV files that the ``mvlearn`` package ships (mvlearn itself is not imported:
  it needs seaborn). Views: ``fac`` (216 profile correlations, integers, divided by 10 and
  rounded: ~6,900 features per object), ``pix`` (240 pixel averages 0..6, ~730), and the
  continuous ``fou`` (76), ``kar`` (64), ``zer`` (47), ``mor`` (6) turned into one feature
  per variable in one of 4 quantile bins (edges from the training objects of the part).
  Feature counts per object range from 6 (``mor``, the weak first view) to ~7,000.
- ``cancer``: scikit-learn's bundled Wisconsin breast-cancer data (569 objects, 2 classes;
  added after every setting was chosen, and never used to choose one). Views: the ten
  measurements of the cell nuclei as their ``se`` (standard errors: the weak first view),
  ``mean`` and ``worst`` values, each variable one feature in one of 8 quantile bins (edges from
  the training objects of the part): 10 features per object per view.
- ``wine``: scikit-learn's bundled wine data (178 objects, 3 classes; added in round 6, after every
  setting was chosen, to judge the defaults and ``mhdp.bof.QuantileBins`` on data nobody tuned on). Views:
  ``basic`` (alcohol, malic acid, ash, alcalinity of ash, magnesium: the first view), ``phenols`` (total
  phenols, flavanoids, nonflavanoid phenols, proanthocyanins, OD280/OD315) and ``colour`` (colour intensity,
  hue, proline), each measurement one feature in one of 4 quantile bins; 12 training and 12 test objects
  per class and part.
- ``motions`` and ``vowels`` (added in round 8, after every setting was chosen; nothing is chosen on them): two
  multichannel time-series data sets that the ``aeon`` package ships (``pip install --no-deps aeon``; aeon itself is
  not imported, its ``.ts`` files are read here), in the authors' official train / test split (``part="all"``).
  ``motions`` is BasicMotions: 80 ten-second smart-watch recordings, 4 activities (standing, walking, running,
  badminton), 40 / 40. Its six channels (``acc_x`` .. ``gyr_z``) are the modalities; each 1 s window (10 samples, step
  2: 46 per recording) becomes one feature, its codeword among 8 (``mhdp.bof.Codebook`` on the window's mean and
  standard deviation, fitted on the training recordings). ``vowels`` is JapaneseVowels: 640 utterances of /ae/ by 9
  speakers, 270 / 370, 7-29 frames of 12 LPC cepstrum coefficients. Views: ``c1_4``, ``c5_8``, ``c9_12`` (each frame's
  coefficients 1-4, 5-8, 9-12) and ``delta`` (the frame-to-frame change of all 12), each frame one feature, its
  codeword among 16. The first view is not fixed for these two: ``first`` is the first modality, and
  ``bench_realdata.py --first all`` runs every view as the first.
- ``appliances`` (round 8, the last check of ``balance="adaptive"``, built after it was fixed): aeon's ACSF1, a day
  of power draw of 10 appliance types, 100 / 100; three descriptors of the same 20-sample windows (``appliances``).
- ``authors``: the authors' Experiment 1 data (17 objects, v/as/ah/h), read in place, not
  resampled. No labels are published: the labels are a 7-group reference partition
  ({1},{2,3,4},{5,6,7},{8},{9,10,11},{12,13,14},{15,16,17}; object 8 alone fits the paper's "metal cup"),
  the categories the MHDP finds in most runs with settings near lambda = 0.1, gamma = 1, alpha0 = 2
  (alpha0 <= 0.5 or gamma = 5 oversplit into 9-12 categories); the test objects are the authors' second
  observations (twins) of the same objects.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
from pathlib import Path

import numpy as np

from mhdp.data import Dataset, load_dataset

AUTHORS_DIR = Path(os.environ.get("MHDP_AUTHORS_DATA", "/work/shared/data/active-perception-mhdp"))
AUTHORS_GROUPS = [[1], [2, 3, 4], [5, 6, 7], [8], [9, 10, 11], [12, 13, 14], [15, 16, 17]]


@dataclasses.dataclass
class Benchmark:
    """A labelled benchmark: training and test Datasets, the weak first modality."""

    name: str
    part: str
    train: Dataset
    test: Dataset
    first: str
    note: str = ""


def _split(labels, seed, n_train, n_test, part):
    """Per class: shuffle (fixed seed), first half of objects -> 'tune', second half -> 'heldout'."""
    rng = np.random.default_rng(seed)
    tr, te = [], []
    for c in np.unique(labels):
        idx = rng.permutation(np.flatnonzero(labels == c))
        half = idx.size // 2
        pool = idx[:half] if part == "tune" else idx[half:]
        if pool.size < n_train + n_test:
            raise ValueError(f"class {c} has {pool.size} objects in part {part}, need {n_train + n_test}")
        tr.extend(pool[:n_train])
        te.extend(pool[n_train:n_train + n_test])
    return np.array(sorted(tr)), np.array(sorted(te))


def _check_part(part):
    if part not in ("tune", "heldout"):
        raise ValueError(f"part must be 'tune' or 'heldout', got {part!r}")


def _dataset(counts, labels, idx, prefix, source):
    return Dataset(tuple(counts), {m: c[idx] for m, c in counts.items()}, [f"{prefix}{i:04d}" for i in idx],
                   labels[idx].astype(np.int64), source=source)


def digits(part="tune", n_train=20, n_test=10, seed=0, dense_scale=20) -> Benchmark:
    """scikit-learn digits in four views (see the module docstring); n_train / n_test per class."""
    from sklearn.datasets import load_digits

    _check_part(part)
    d = load_digits()
    img = d.images.astype(np.int64)  # (n, 8, 8), 0..16
    n = img.shape[0]
    counts = {
        "rows": img.sum(axis=2),
        "cols": img.sum(axis=1),
        "blur": img.reshape(n, 4, 2, 4, 2).sum(axis=(2, 4)).reshape(n, 16),
        "pix": img.reshape(n, 64) * int(dense_scale),
    }
    y = d.target.astype(np.int64)
    tr, te = _split(y, seed, n_train, n_test, part)
    return Benchmark("digits", part, _dataset(counts, y, tr, "d", "sklearn digits"),
                     _dataset(counts, y, te, "d", "sklearn digits"), first="rows",
                     note=f"pix = 64 pixels x {dense_scale}")


def _mfeat_dir() -> Path:
    spec = importlib.util.find_spec("mvlearn")
    if spec is None or spec.origin is None:
        raise ImportError("the mfeat benchmark needs the data files of the mvlearn package: pip install --no-deps mvlearn")
    return Path(spec.origin).parent / "datasets" / "UCImultifeature"


def _quantile_bins(x_train, x, n_bins):
    """One token per variable, in the variable's quantile bin (edges from the training rows)."""
    qs = np.linspace(0, 1, n_bins + 1)[1:-1]
    out = np.zeros((x.shape[0], x.shape[1] * n_bins), dtype=np.int64)
    for f in range(x.shape[1]):
        edges = np.unique(np.quantile(x_train[:, f], qs))
        b = np.searchsorted(edges, x[:, f], side="right")
        out[np.arange(x.shape[0]), f * n_bins + b] = 1
    return out


def mfeat(part="tune", n_train=20, n_test=10, seed=0, fac_divisor=10, n_bins=4) -> Benchmark:
    """UCI multiple features in six views (see the module docstring); n_train / n_test per class."""
    _check_part(part)
    root = _mfeat_dir()
    raw = {}
    y = None
    for v in ("fou", "fac", "kar", "pix", "zer", "mor"):
        a = np.genfromtxt(root / f"mfeat-{v}.csv", delimiter=",")[1:]
        raw[v] = a[:, :-1]
        y = a[:, -1].astype(np.int64)
    tr, te = _split(y, seed, n_train, n_test, part)
    counts = {"fac": np.rint(raw["fac"] / fac_divisor).astype(np.int64), "pix": np.rint(raw["pix"]).astype(np.int64)}
    for v in ("fou", "kar", "zer", "mor"):
        counts[v] = _quantile_bins(raw[v][tr], raw[v], n_bins)
    order = ("mor", "fou", "kar", "zer", "pix", "fac")
    counts = {m: counts[m] for m in order}
    return Benchmark("mfeat", part, _dataset(counts, y, tr, "m", "UCI mfeat (mvlearn)"),
                     _dataset(counts, y, te, "m", "UCI mfeat (mvlearn)"), first="mor",
                     note=f"fac / {fac_divisor}; continuous views in {n_bins} quantile bins")


def cancer(part="tune", n_train=50, n_test=50, seed=0, n_bins=8) -> Benchmark:
    """scikit-learn's breast-cancer data in three views (see the module docstring); n_train / n_test per class."""
    from sklearn.datasets import load_breast_cancer

    _check_part(part)
    d = load_breast_cancer()
    x, y = d.data, d.target.astype(np.int64)
    tr, te = _split(y, seed, n_train, n_test, part)
    # the 30 columns are the ten measurements' means, standard errors and worst values, in that order
    views = {"se": x[:, 10:20], "mean": x[:, 0:10], "worst": x[:, 20:30]}
    counts = {v: _quantile_bins(a[tr], a, n_bins) for v, a in views.items()}
    src = "sklearn breast cancer"
    return Benchmark("cancer", part, _dataset(counts, y, tr, "c", src), _dataset(counts, y, te, "c", src), first="se",
                     note=f"ten variables per view in {n_bins} quantile bins; not used to choose any setting")


def wine(part="tune", n_train=12, n_test=12, seed=0, n_bins=4) -> Benchmark:
    """scikit-learn's wine data in three views of chemical measurements, binned by mhdp.bof.QuantileBins."""
    from sklearn.datasets import load_wine

    from mhdp.bof import QuantileBins

    _check_part(part)
    d = load_wine()
    x, y = d.data, d.target.astype(np.int64)
    tr, te = _split(y, seed, n_train, n_test, part)
    # alcohol, malic acid, ash, alcalinity, magnesium | phenols, flavanoids, nonflavanoid phenols,
    # proanthocyanins, OD280/OD315 | colour intensity, hue, proline
    views = {"basic": [0, 1, 2, 3, 4], "phenols": [5, 6, 7, 8, 11], "colour": [9, 10, 12]}
    counts = {v: QuantileBins(n_bins).fit(x[tr][:, cols]).transform(x[:, cols]) for v, cols in views.items()}
    src = "sklearn wine"
    return Benchmark("wine", part, _dataset(counts, y, tr, "w", src), _dataset(counts, y, te, "w", src), first="basic",
                     note=f"13 measurements in three views, {n_bins} quantile bins each (mhdp.bof.QuantileBins); "
                          "added after every setting was chosen")


def authors(part="tune", data_dir=None) -> Benchmark:
    """The authors' Experiment 1 data, no resampling; labels = the 7-group reference partition (AUTHORS_GROUPS)."""
    root = Path(data_dir) if data_dir is not None else AUTHORS_DIR
    train = load_dataset(root, "training")
    test = load_dataset(root, "test")
    lab = np.zeros(train.n_objects, dtype=np.int64)
    for g, objs in enumerate(AUTHORS_GROUPS):
        for o in objs:
            lab[o - 1] = g
    train = dataclasses.replace(train, labels=lab)
    pos = {o: i for i, o in enumerate(train.object_ids)}
    test = dataclasses.replace(test, labels=np.array([lab[pos[o]] for o in test.object_ids], dtype=np.int64))
    return Benchmark("authors", "all", train, test, first="v", note="labels: 7-group reference partition; test = twins")


def _aeon_dir(name) -> Path:
    spec = importlib.util.find_spec("aeon")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(f"the {name} benchmark needs the data files of the aeon package: pip install --no-deps aeon")
    return Path(list(spec.submodule_search_locations)[0]) / "datasets" / "data" / name


def _read_ts(path: Path):
    """A multivariate .ts file: a list of (n_channels, length) arrays and the class labels (strings)."""
    series, labels, data = [], [], False
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if not data:
            data = line.lower() == "@data"
            continue
        *chans, lab = line.split(":")
        series.append(np.array([[float(v) for v in c.split(",")] for c in chans]))
        labels.append(lab)
    return series, labels


def _timeseries(name, prefix, views, n_words, seed, note):
    """Official TRAIN / TEST split; one Codebook per view on the training objects' local descriptors."""
    from mhdp.bof import Codebook

    root = _aeon_dir(name)
    (s_tr, l_tr), (s_te, l_te) = _read_ts(root / f"{name}_TRAIN.ts"), _read_ts(root / f"{name}_TEST.ts")
    classes = sorted(set(l_tr), key=lambda c: (len(c), c))
    lab = {c: i for i, c in enumerate(classes)}
    counts_tr, counts_te = {}, {}
    for v, describe in views.items():
        f_tr, f_te = [describe(x) for x in s_tr], [describe(x) for x in s_te]
        cb = Codebook(n_words, random_state=seed, modality=v).fit(f_tr)
        counts_tr[v], counts_te[v] = cb.transform(f_tr), cb.transform(f_te)

    def ds(counts, labels, tag):
        y = np.array([lab[c] for c in labels], dtype=np.int64)
        return Dataset(tuple(counts), counts, [f"{prefix}{tag}{i:03d}" for i in range(y.size)], y, source=f"aeon {name}")

    return Benchmark(prefix, "all", ds(counts_tr, l_tr, "tr"), ds(counts_te, l_te, "te"), first=next(iter(views)),
                     note=note)


def _windows(x, width=10, step=2):
    """Mean and standard deviation of each window of one channel: (n_windows, 2)."""
    starts = range(0, x.size - width + 1, step)
    w = np.stack([x[s:s + width] for s in starts])
    return np.column_stack([w.mean(axis=1), w.std(axis=1)])


def motions(part="all", seed=0, n_words=8) -> Benchmark:
    """aeon's BasicMotions (smart-watch accelerometer and gyroscope, 4 activities): one modality per channel.

    The official split is the only one: ``part`` is ignored, as for ``authors``.
    """
    names = ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"]
    views = {n: (lambda x, c=c: _windows(x[c])) for c, n in enumerate(names)}
    return _timeseries("BasicMotions", "motions", views, n_words, seed,
                       f"1 s windows (mean, sd) in {n_words} codewords per channel; added after every setting was chosen")


def vowels(part="all", seed=0, n_words=16) -> Benchmark:
    """aeon's JapaneseVowels (9 speakers, LPC cepstra per frame): three coefficient bands and their deltas.

    The official split is the only one: ``part`` is ignored, as for ``authors``.
    """
    views = {"c1_4": lambda x: x[0:4].T, "c5_8": lambda x: x[4:8].T, "c9_12": lambda x: x[8:12].T,
             "delta": lambda x: np.diff(x, axis=1).T}
    return _timeseries("JapaneseVowels", "vowels", views, n_words, seed,
                       f"frames in {n_words} codewords per view; added after every setting was chosen")


def _halves(x, width=20, step=10):
    """Windows of a log-scaled power series: their mean, SD and first-minus-second-half mean, each (n, 1)."""
    z = np.log1p(np.maximum(x, 0.0))
    w = np.stack([z[s:s + width] for s in range(0, z.size - width + 1, step)])
    h = width // 2
    return w.mean(axis=1)[:, None], w.std(axis=1)[:, None], (w[:, :h].mean(axis=1) - w[:, h:].mean(axis=1))[:, None]


def appliances(part="all", seed=0, n_words=12) -> Benchmark:
    """aeon's ACSF1 (a day of an appliance's power draw, 10 appliance types): three descriptors of the same windows.

    Added in round 8 as the last check of ``balance="adaptive"``, its design fixed before any result was seen. The
    official split (100 / 100; ``part`` is ignored). Each 20-sample window (step 10: 145 per series) of
    log(1 + power) is one feature in each view: ``level`` (its mean), ``spread`` (its SD) and ``trend`` (the mean of
    its first half minus that of its second), each in ``n_words`` codewords.
    """
    views = {"level": lambda x: _halves(x[0])[0], "spread": lambda x: _halves(x[0])[1],
             "trend": lambda x: _halves(x[0])[2]}
    return _timeseries("ACSF1", "appliances", views, n_words, seed,
                       f"20-sample windows of log power in {n_words} codewords per view; the last check of round 8")


BUILDERS = {"digits": digits, "mfeat": mfeat, "cancer": cancer, "wine": wine, "authors": authors,
            "motions": motions, "vowels": vowels, "appliances": appliances}
