"""Reading bag-of-features data: the generic layout and the authors' published layout.

Two layouts are read by :func:`load_dataset` and give one :class:`Dataset`:

* **Generic**: a directory holding one ``<modality>.csv`` per modality (rows =
  objects, comma- or whitespace-separated non-negative integer counts), an
  optional ``labels.csv`` (one integer per object, ``-1`` = none) and an
  optional ``modalities.toml`` with per-modality settings::

      [v]
      weight = 1.0      # w^m
      alpha0 = 1.0      # Dirichlet alpha0^m
      resample = 100    # N^m, the count each histogram is resampled to

      [actions]         # optional: actions yielding several modalities
      shake = ["as", "h"]

* **Authors'** (Taniguchi et al., `tanichu/data-active-perception-hmdp`,
  folder ``modality-data/``): ``training/<m>data.csv`` (row n = object n) and
  ``test/object<NN>_<m>.csv`` (one histogram per file), modalities v, as, ah,
  h. Some of those files end in blank spreadsheet rows (``,,,,``): blank rows
  at the end of a file are ignored, a blank row between data rows is an error.

Every problem (ragged rows, negative or non-integer counts, NaN, a wrong
number of bins, an empty object, an unknown modality) raises
:class:`mhdp.errors.DataError` naming the file, row and modality.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ._validation import check_random_state
from .errors import DataError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Dataset",
    "load_dataset",
    "load_object",
    "load_objects",
    "read_count_matrix",
    "resample_counts",
    "validate_observation",
    "PAPER_RESAMPLE",
    "PAPER_MODALITIES",
]

#: The paper's modalities of Experiment 1, in its order.
PAPER_MODALITIES = ("v", "as", "ah", "h")
#: The counts N^m the paper resampled each Experiment 1 histogram to.
PAPER_RESAMPLE = {"v": 100, "as": 80, "ah": 130, "h": 30}

_SPLIT = re.compile(r"[,\s]+")


@dataclasses.dataclass
class Dataset:
    """Bag-of-features counts of several objects in several modalities.

    Attributes
    ----------
    modalities : tuple of str
        Modality names, in a fixed order.
    counts : dict
        Modality name -> (J, d_m) int64 array of counts (rows = objects). A
        row of zeros means the modality was not observed for that object.
    object_ids : list of str
        One id per object.
    labels : ndarray of shape (J,) or None
        Integer class labels (``-1`` = none), if known.
    settings : dict
        Per-modality settings read from ``modalities.toml``
        (``weight``, ``alpha0``, ``resample``).
    actions : dict or None
        Action name -> tuple of modalities, if the data defines actions.
    source : str
        Where the data came from.
    """

    modalities: tuple
    counts: dict
    object_ids: list
    labels: np.ndarray | None = None
    settings: dict = dataclasses.field(default_factory=dict)
    actions: dict | None = None
    source: str = "<memory>"

    def __post_init__(self):
        self.modalities = tuple(self.modalities)
        if not self.modalities:
            raise DataError("a dataset needs at least one modality", path=self.source)
        counts = {}
        n = None
        for m in self.modalities:
            if m not in self.counts:
                raise DataError("no counts given", path=self.source, modality=m)
            arr = _as_count_matrix(self.counts[m], path=self.source, modality=m)
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise DataError(
                    f"has {arr.shape[0]} objects where {self.modalities[0]!r} has {n}",
                    path=self.source,
                    modality=m,
                )
            counts[m] = arr
        extra = set(self.counts) - set(self.modalities)
        if extra:
            raise DataError(f"counts given for unknown modalities {sorted(extra)}", path=self.source)
        self.counts = counts
        if self.object_ids is None:
            self.object_ids = [f"object{j + 1:02d}" for j in range(n)]
        self.object_ids = [str(o) for o in self.object_ids]
        if len(self.object_ids) != n:
            raise DataError(f"{len(self.object_ids)} object ids for {n} objects", path=self.source)
        if self.labels is not None:
            lab = np.asarray(self.labels)
            if lab.shape != (n,) or not np.issubdtype(lab.dtype, np.integer):
                raise DataError(f"labels must be {n} integers", path=self.source)
            self.labels = lab.astype(np.int64)
        total = sum(self.counts[m].sum(axis=1) for m in self.modalities)
        empty = np.flatnonzero(total == 0)
        if empty.size:
            raise DataError(
                f"object {self.object_ids[empty[0]]!r} is empty: it has no counts in any modality",
                path=self.source,
                row=int(empty[0]) + 1,
            )
        if self.actions is not None:
            self.actions = _check_actions(self.actions, self.modalities, self.source)

    @property
    def n_objects(self) -> int:
        """Number of objects J."""
        return len(self.object_ids)

    @property
    def dims(self) -> dict:
        """Modality name -> number of bins d_m."""
        return {m: int(self.counts[m].shape[1]) for m in self.modalities}

    def observation(self, j: int, modalities: Sequence[str] | None = None) -> dict:
        """The counts of object ``j`` as a mapping modality -> (d_m,) array."""
        mods = self.modalities if modalities is None else modalities
        return {m: self.counts[m][j].copy() for m in mods}

    def subset(self, objects=None, modalities=None) -> "Dataset":
        """A dataset restricted to some objects (indices) and/or modalities."""
        idx = np.arange(self.n_objects) if objects is None else np.asarray(objects, dtype=np.int64)
        mods = self.modalities if modalities is None else tuple(modalities)
        for m in mods:
            if m not in self.counts:
                raise DataError(f"unknown modality; the data has {list(self.modalities)}", modality=m)
        return Dataset(
            modalities=mods,
            counts={m: self.counts[m][idx] for m in mods},
            object_ids=[self.object_ids[i] for i in idx],
            labels=None if self.labels is None else self.labels[idx],
            settings={m: dict(v) for m, v in self.settings.items() if m in mods},
            actions=None,
            source=self.source,
        )

    def resampled(self, n_per_modality: Mapping[str, int], random_state=None) -> "Dataset":
        """A copy whose histograms are resampled to fixed totals (see :func:`resample_counts`)."""
        rng = check_random_state(random_state)
        counts = {}
        for m in self.modalities:
            if m in n_per_modality and n_per_modality[m] is not None:
                counts[m] = resample_counts(self.counts[m], int(n_per_modality[m]), rng)
            else:
                counts[m] = self.counts[m].copy()
        return dataclasses.replace(self, counts=counts)


def resample_counts(counts, n: int, random_state=None) -> np.ndarray:
    """Resample histograms to ``n`` features each, as the paper does.

    Each non-empty row h is replaced by a draw from Multinomial(n, h / sum(h));
    an all-zero row (modality not observed) stays zero.

    Parameters
    ----------
    counts : array_like of shape (d,) or (J, d)
        Non-negative counts.
    n : int
        The total each histogram is resampled to.
    random_state : None, int or numpy.random.Generator
    """
    rng = check_random_state(random_state)
    arr = np.asarray(counts)
    one = arr.ndim == 1
    arr = np.atleast_2d(arr).astype(np.float64)
    if n < 0:
        raise DataError(f"resample count must be >= 0, got {n}")
    out = np.zeros(arr.shape, dtype=np.int64)
    tot = arr.sum(axis=1)
    for j in np.flatnonzero(tot > 0):
        out[j] = rng.multinomial(n, arr[j] / tot[j])
    return out[0] if one else out


# ---------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------


def _parse_count(tok: str, path, row, modality, col):
    try:
        val = int(tok)
    except ValueError:
        try:
            f = float(tok)
        except ValueError:
            raise DataError(f"column {col}: {tok!r} is not a number", path=path, row=row, modality=modality) from None
        if not np.isfinite(f):
            raise DataError(f"column {col}: {tok!r} is not a finite count", path=path, row=row, modality=modality)
        if f != int(f):
            raise DataError(f"column {col}: {tok!r} is not an integer count", path=path, row=row, modality=modality)
        val = int(f)
    if val < 0:
        raise DataError(f"column {col}: negative count {val}", path=path, row=row, modality=modality)
    return val


def read_count_matrix(path, modality: str | None = None, n_bins: int | None = None) -> np.ndarray:
    """Read a count matrix from a text file (rows = histograms).

    Values are separated by commas and/or whitespace. Blank rows (empty, or
    only separators such as ``,,,,``) at the end of the file are ignored;
    a blank row followed by data is an error, as are ragged rows, negative,
    non-integer or non-finite values.

    Parameters
    ----------
    path : path-like
    modality : str, optional
        Named in error messages.
    n_bins : int, optional
        The number of bins every row must have.

    Returns
    -------
    ndarray of shape (rows, d), int64
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError("no such file", path=path, modality=modality) from None
    except UnicodeDecodeError:
        raise DataError("not a text file", path=path, modality=modality) from None
    except OSError as exc:
        raise DataError(f"cannot read: {exc.strerror}", path=path, modality=modality) from None
    rows: list[list[int]] = []
    blank_at = None
    width = n_bins
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        toks = [t for t in _SPLIT.split(stripped) if t != ""]
        if not toks:
            if blank_at is None:
                blank_at = lineno
            continue
        if blank_at is not None:
            raise DataError(
                f"blank row {blank_at} between data rows (only trailing blank rows are allowed)",
                path=path,
                row=lineno,
                modality=modality,
            )
        if "," in stripped:
            # keep empty fields between commas visible: they are missing values
            fields = [f.strip() for f in stripped.split(",")]
            if any(f == "" for f in fields):
                raise DataError(
                    f"empty field in column {fields.index('') + 1}", path=path, row=lineno, modality=modality
                )
            toks = fields
        vals = [_parse_count(t, path, lineno, modality, c + 1) for c, t in enumerate(toks)]
        if width is None:
            width = len(vals)
        elif len(vals) != width:
            what = "expected" if n_bins is not None else "the first row has"
            raise DataError(
                f"has {len(vals)} values, {what} {width} bins", path=path, row=lineno, modality=modality
            )
        rows.append(vals)
    if not rows:
        raise DataError("holds no data rows", path=path, modality=modality)
    return np.asarray(rows, dtype=np.int64)


def _as_count_matrix(arr, path=None, modality=None) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim != 2:
        raise DataError(f"counts must be a 2-D (objects x bins) array, got shape {a.shape}", path=path, modality=modality)
    if a.shape[1] == 0:
        raise DataError("has no bins", path=path, modality=modality)
    if a.dtype.kind == "b" or a.dtype.kind not in "iuf":
        raise DataError(f"counts must be numbers, got dtype {a.dtype}", path=path, modality=modality)
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        if bad.any():
            r = int(np.argwhere(bad)[0][0])
            raise DataError("contains NaN or infinite values", path=path, row=r + 1, modality=modality)
        nonint = a != np.round(a)
        if nonint.any():
            r = int(np.argwhere(nonint)[0][0])
            raise DataError("contains non-integer counts", path=path, row=r + 1, modality=modality)
    neg = a < 0
    if neg.any():
        r = int(np.argwhere(neg)[0][0])
        raise DataError("contains negative counts", path=path, row=r + 1, modality=modality)
    return a.astype(np.int64)


def validate_observation(observation: Mapping, dims: Mapping[str, int], source=None) -> dict:
    """Check a new object's observation (modality -> (d_m,) counts) against a model's modalities.

    Returns a dict of int64 arrays. Raises :class:`DataError` on an unknown
    modality, a wrong number of bins, bad counts, or an object with no counts.
    """
    if not isinstance(observation, Mapping):
        raise DataError("an observation must map modality names to count vectors", path=source)
    out = {}
    for m, v in observation.items():
        if m not in dims:
            raise DataError(f"unknown modality; the model has {list(dims)}", path=source, modality=m)
        a = np.asarray(v)
        if a.ndim == 2 and a.shape[0] == 1:
            a = a[0]
        if a.ndim != 1:
            raise DataError(f"expected one histogram of {dims[m]} bins, got shape {a.shape}", path=source, modality=m)
        if a.shape[0] != dims[m]:
            raise DataError(f"has {a.shape[0]} bins, the model expects {dims[m]}", path=source, modality=m)
        out[m] = _as_count_matrix(a[None, :], path=source, modality=m)[0]
    if not out or all(v.sum() == 0 for v in out.values()):
        raise DataError("the object is empty: no counts in any modality", path=source)
    return out


# ---------------------------------------------------------------------------
# Layouts
# ---------------------------------------------------------------------------

_AUTHORS_TRAIN = re.compile(r"^(?P<m>[A-Za-z0-9]+)data\.csv$")
_OBJECT_FILE = re.compile(r"^(?P<obj>.+)_(?P<m>[A-Za-z0-9]+)\.(csv|txt)$")


def _read_settings(path: Path, modalities) -> tuple[dict, dict | None]:
    try:
        conf = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"not valid TOML: {exc}", path=path) from None
    settings = {}
    actions = None
    for key, val in conf.items():
        if key == "actions":
            if not isinstance(val, dict):
                raise DataError("[actions] must be a table of action = [modalities]", path=path)
            actions = {str(a): tuple(v) if isinstance(v, list) else (v,) for a, v in val.items()}
            continue
        if key not in modalities:
            raise DataError(f"settings for unknown modality; the data has {list(modalities)}", path=path, modality=key)
        if not isinstance(val, dict):
            raise DataError("settings must be a table", path=path, modality=key)
        entry = {}
        for name, v in val.items():
            if name not in ("weight", "alpha0", "resample"):
                raise DataError(f"unknown setting {name!r} (known: weight, alpha0, resample)", path=path, modality=key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                if not (name == "resample" and isinstance(v, int) and not isinstance(v, bool) and v > 0):
                    raise DataError(f"{name} must be a positive number, got {v!r}", path=path, modality=key)
            if name == "resample" and (not isinstance(v, int) or isinstance(v, bool)):
                raise DataError(f"resample must be a positive integer, got {v!r}", path=path, modality=key)
            entry[name] = v
        settings[key] = entry
    return settings, actions


def _check_actions(actions, modalities, source) -> dict:
    out = {}
    for a, mods in actions.items():
        mods = tuple(mods)
        if not mods:
            raise DataError(f"action {a!r} yields no modality", path=source)
        for m in mods:
            if m not in modalities:
                raise DataError(f"action {a!r} names an unknown modality; the data has {list(modalities)}", path=source, modality=m)
        out[str(a)] = mods
    return out


def _load_generic(root: Path) -> Dataset:
    files = sorted(p for p in root.iterdir() if p.is_file() and p.suffix == ".csv" and p.stem != "labels")
    if not files:
        raise DataError("no <modality>.csv files found", path=root)
    mods = [p.stem for p in files]
    counts = {}
    n = None
    for p, m in zip(files, mods):
        counts[m] = read_count_matrix(p, modality=m)
        if n is None:
            n, first = counts[m].shape[0], m
        elif counts[m].shape[0] != n:
            raise DataError(f"has {counts[m].shape[0]} rows (objects) where {first}.csv has {n}", path=p, modality=m)
    labels = None
    lp = root / "labels.csv"
    if lp.exists():
        raw = _read_labels(lp)
        if raw.shape[0] != n:
            raise DataError(f"has {raw.shape[0]} labels for {n} objects", path=lp)
        labels = raw
    settings, actions = {}, None
    sp = root / "modalities.toml"
    if sp.exists():
        settings, actions = _read_settings(sp, mods)
    # object ids: optional objects.txt, else object01...
    ids = [f"object{j + 1:02d}" for j in range(n)]
    op = root / "objects.txt"
    if op.exists():
        ids = [ln.strip() for ln in op.read_text(encoding="utf-8").splitlines() if ln.strip()]
        if len(ids) != n:
            raise DataError(f"names {len(ids)} objects, the data has {n}", path=op)
    return Dataset(tuple(mods), counts, ids, labels, settings, actions, source=str(root))


def _read_labels(path: Path) -> np.ndarray:
    vals = []
    blank = None
    for lineno, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), start=1):
        s = line.strip().strip(",")
        if not s:
            blank = blank or lineno
            continue
        if blank is not None:
            raise DataError(f"blank row {blank} between labels", path=path, row=lineno)
        try:
            vals.append(int(s))
        except ValueError:
            raise DataError(f"{s!r} is not an integer label", path=path, row=lineno) from None
    return np.asarray(vals, dtype=np.int64)


def _load_authors_training(root: Path) -> Dataset:
    found = {}
    for p in root.iterdir():
        mt = _AUTHORS_TRAIN.match(p.name)
        if mt and p.is_file():
            found[mt.group("m")] = p
    mods = [m for m in PAPER_MODALITIES if m in found] + sorted(set(found) - set(PAPER_MODALITIES))
    counts = {m: read_count_matrix(found[m], modality=m) for m in mods}
    n = counts[mods[0]].shape[0]
    for m in mods:
        if counts[m].shape[0] != n:
            raise DataError(f"has {counts[m].shape[0]} rows where {mods[0]}data.csv has {n}", path=found[m], modality=m)
    ids = [f"object{j + 1:02d}" for j in range(n)]
    return Dataset(tuple(mods), counts, ids, None, {}, None, source=str(root))


def _group_object_files(paths: Sequence[Path]) -> dict:
    groups: dict = {}
    for p in paths:
        mt = _OBJECT_FILE.match(p.name)
        if not mt:
            raise DataError("an object file must be named <anything>_<modality>.csv", path=p)
        groups.setdefault(mt.group("obj"), {})
        m = mt.group("m")
        if m in groups[mt.group("obj")]:
            raise DataError("given twice for the same object", path=p, modality=m)
        groups[mt.group("obj")][m] = p
    return groups


def _read_object_files(files: Mapping[str, Path], dims: Mapping[str, int] | None = None) -> dict:
    obs = {}
    for m, p in files.items():
        if dims is not None and m not in dims:
            raise DataError(f"unknown modality; the model has {list(dims)}", path=p, modality=m)
        mat = read_count_matrix(p, modality=m, n_bins=None if dims is None else dims[m])
        if mat.shape[0] != 1:
            raise DataError(f"holds {mat.shape[0]} histograms, an object file holds one", path=p, modality=m)
        obs[m] = mat[0]
    return obs


def _load_authors_test(root: Path) -> Dataset:
    files = sorted(p for p in root.iterdir() if p.is_file() and _OBJECT_FILE.match(p.name))
    groups = _group_object_files(files)
    mods_seen = set()
    for g in groups.values():
        mods_seen |= set(g)
    mods = [m for m in PAPER_MODALITIES if m in mods_seen] + sorted(mods_seen - set(PAPER_MODALITIES))
    obs = {}
    dims: dict = {}
    for obj in sorted(groups):
        o = _read_object_files(groups[obj])
        for m, v in o.items():
            if m in dims and dims[m] != v.shape[0]:
                raise DataError(f"has {v.shape[0]} bins where other objects have {dims[m]}", path=groups[obj][m], modality=m)
            dims[m] = v.shape[0]
        obs[obj] = o
    ids = sorted(obs)
    counts = {m: np.zeros((len(ids), dims[m]), dtype=np.int64) for m in mods}
    for j, obj in enumerate(ids):
        for m, v in obs[obj].items():
            counts[m][j] = v
    return Dataset(tuple(mods), counts, ids, None, {}, None, source=str(root))


def load_dataset(path, split: str = "training") -> Dataset:
    """Load a dataset from a directory in the generic or the authors' layout.

    Parameters
    ----------
    path : path-like
        A generic-layout directory; the authors' root (holding ``training/``
        and ``test/``); or the authors' ``training/`` or ``test/`` folder.
    split : {"training", "test"}
        Which part of the authors' root to read (ignored otherwise).

    Returns
    -------
    Dataset
    """
    root = Path(path)
    if not root.exists():
        raise DataError("no such directory", path=root)
    if not root.is_dir():
        raise DataError("a dataset is a directory (see the README for its layout)", path=root)
    if split not in ("training", "test"):
        raise DataError(f"split must be 'training' or 'test', got {split!r}", path=root)
    if (root / "training").is_dir() or (root / "test").is_dir():
        sub = root / split
        if not sub.is_dir():
            raise DataError(f"no {split}/ folder", path=root)
        root = sub
    names = [p.name for p in root.iterdir() if p.is_file()]
    if any(_AUTHORS_TRAIN.match(n) for n in names):
        return _load_authors_training(root)
    if any(_OBJECT_FILE.match(n) for n in names) and not any(n == "labels.csv" for n in names):
        return _load_authors_test(root)
    return _load_generic(root)


def load_object(paths, dims: Mapping[str, int] | None = None) -> tuple[str, dict]:
    """Load one new object: histogram files ``<name>_<modality>.csv`` or a directory.

    A directory holds one ``<modality>.csv`` file with one row each. Returns
    ``(name, observation)``; with ``dims`` the modalities and bins are checked.
    """
    objs = load_objects(paths if isinstance(paths, (list, tuple)) else [paths], dims)
    if len(objs) != 1:
        raise DataError(f"expected one object, the files hold {len(objs)}: {[o for o, _ in objs]}")
    return objs[0]


def load_objects(paths: Sequence, dims: Mapping[str, int] | None = None) -> list:
    """Load several objects from files and/or directories; see :func:`load_object`.

    Files are grouped by their name before the last underscore; each directory
    is one object. Returns a list of ``(name, observation)``.
    """
    out = []
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            fs = {q.stem: q for q in sorted(p.iterdir()) if q.is_file() and q.suffix == ".csv"}
            if not fs:
                raise DataError("holds no <modality>.csv file", path=p)
            obs = _read_object_files(fs, dims)
            out.append((p.name, validate_observation(obs, dims or {m: v.shape[0] for m, v in obs.items()}, source=p)))
        elif p.exists():
            files.append(p)
        else:
            raise DataError("no such file or directory", path=p)
    for name, g in _group_object_files(files).items():
        obs = _read_object_files(g, dims)
        src = ", ".join(str(q) for q in g.values())
        out.append((name, validate_observation(obs, dims or {m: v.shape[0] for m, v in obs.items()}, source=src)))
    return out
