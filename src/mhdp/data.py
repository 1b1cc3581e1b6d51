"""Reading bag-of-features data: the generic, the authors' and the object-file layouts.

Three layouts are read by :func:`load_dataset` and give one :class:`Dataset`
(pass ``layout=`` to choose; ``"auto"`` recognises them, see below):

* **generic**: a directory holding one ``<modality>.csv`` per modality (rows =
  objects, comma- or whitespace-separated non-negative integer counts), an
  optional ``labels.csv`` (one integer per object, ``-1`` = none), an optional
  ``objects.txt`` (one object id per line) and an optional ``modalities.toml``
  with per-modality settings::

      [v]
      weight = 1.0      # w^m, finite, > 0 and <= MAX_SETTING
      alpha0 = 1.0      # Dirichlet alpha0^m, the same bounds
      resample = 100    # N^m, an integer in 1..MAX_RESAMPLE
      variables = 10    # the modality is 10 variables of d / 10 bins each, one feature per
                        # variable (e.g. quantile bins): one categorical per variable (MHDP variables)

      [actions]         # optional: actions yielding several modalities
      shake = ["as", "h"]

  A first line ``layout = "generic"`` (``mhdp bof transform`` writes it) says
  the folder is in this layout: it is read so without ``layout=``, whatever
  its file names (``slow_audio.csv`` also fits the object-file pattern).

* **authors** (Taniguchi et al., `tanichu/data-active-perception-hmdp`,
  folder ``modality-data/``): a root holding ``training/`` and/or ``test/``
  (``split=`` chooses), or one of these folders. ``training/<m>data.csv``
  (row n = object n) and ``test/<object>_<m>.csv`` (one histogram per file),
  modalities v, as, ah, h. Some of those files end in blank spreadsheet rows
  (``,,,,``): blank rows at the end of a file are ignored, a blank row between
  data rows is an error.

* **objects**: a directory of object files ``<object>_<modality>.csv`` (or
  ``.txt``), one histogram each (the authors' ``test/`` folder is one). An
  object without a file for some modality has a zero row there (not observed),
  listed in :attr:`Dataset.missing`, and :func:`load_dataset` warns
  (:class:`MissingModalityWarning`).

Every file in the folder must belong to its layout; only hidden files (names
starting with ``.``) and ``README*``, ``LICENSE*``, ``COPYING*`` files are
ignored. ``layout="auto"`` reads a folder with ``training/`` or ``test/`` as
the authors' root, a folder holding only ``<m>data.csv`` files as the authors'
training folder, one holding only ``<object>_<m>.csv`` files as object files,
and one holding neither kind as generic; it refuses any mixture, naming the
files, rather than guess (pass ``layout=`` then; CLI ``--layout``).

Every problem (ragged rows, negative, non-integer, non-finite or too large
counts, a wrong number of bins, an empty object, an unknown modality, a broken
symbolic link, a file that is not UTF-8, a bad id or setting) raises
:class:`mhdp.errors.DataError` naming the file, row, column and modality where
they apply.

Raw feature tables (one row per feature vector, before any codebook: ``mhdp
bof``) are read by :mod:`mhdp.rawdata`; the file and row primitives both use
are in :mod:`mhdp._textio`.
"""

from __future__ import annotations

import dataclasses
import os
import re
import warnings
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ._validation import (
    check_int,
    check_modality_name,
    check_name,
    check_positive,
    check_random_state,
    default_object_ids,
    normalize_actions,
    printable,
)
from ._textio import (
    _FLOAT_TOKEN,
    _IGNORED,
    _INT_TOKEN,
    _NONFINITE_TOKEN,
    _check_ids,
    _data_rows,
    _error,
    _kind,
    _lines,
    _read_object_ids,
    _read_text,
    _show,
)
from .errors import DataError, InputError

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
    "printable",
    "MissingModalityWarning",
    "LAYOUTS",
    "MAX_COUNT",
    "MAX_SETTING",
    "MAX_RESAMPLE",
    "PAPER_RESAMPLE",
    "PAPER_MODALITIES",
]

#: The paper's modalities of Experiment 1, in its order.
PAPER_MODALITIES = ("v", "as", "ah", "h")
#: The counts N^m the paper resampled each Experiment 1 histogram to.
PAPER_RESAMPLE = {"v": 100, "as": 80, "ah": 130, "h": 30}
#: The largest count accepted in one bin, and the largest total of one object
#: in one modality (the sum of its row): 2**31 - 1.
MAX_COUNT = 2**31 - 1
#: The largest ``weight`` and ``alpha0`` accepted in settings.
MAX_SETTING = 1e6
#: The largest ``resample`` count N^m accepted in settings.
MAX_RESAMPLE = 10**7
#: The values of ``layout=`` accepted by :func:`load_dataset`.
LAYOUTS = ("auto", "generic", "authors", "objects")

_SIDE_FILES = ("labels.csv", "modalities.toml", "objects.txt")
_SETTINGS = ("weight", "alpha0", "resample", "variables")
_AUTHORS_TRAIN = re.compile(r"^(?P<m>[A-Za-z0-9]+)data\.csv$")
_OBJECT_FILE = re.compile(r"^(?P<obj>.+)_(?P<m>[A-Za-z0-9]+)\.(csv|txt)$")


class MissingModalityWarning(UserWarning):
    """Some objects lack a file for some modality: their counts there are zero (not observed)."""


# ---------------------------------------------------------------------------
# The dataset
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class Dataset:
    """Bag-of-features counts of several objects in several modalities.

    Every field is checked on construction, with the same checks as the files
    (:class:`mhdp.errors.DataError` naming ``source``, row and modality).

    Attributes
    ----------
    modalities : tuple of str
        Modality names, in a fixed order: distinct, each what a folder can hold as ``<name>.csv`` (the one check
        of every modality name, :func:`mhdp._validation.check_modality_name`: no control characters, path
        separators, leading dot or reserved name).
    counts : dict
        Modality name -> (J, d_m) int64 array of counts (rows = objects), each
        count and each row total at most :data:`MAX_COUNT`. A row of zeros
        means the modality was not observed for that object (see
        :attr:`missing` and :meth:`observed_modalities`).
    object_ids : list of str
        One distinct, non-empty id per object, without control or format
        characters (``None`` gives ``object01``, ``object02``, ...).
    labels : ndarray of shape (J,) or None
        Integer class labels (``-1`` = none), if known.
    settings : dict
        Per-modality settings (``weight``, ``alpha0``, ``resample``, ``variables``), e.g. from
        ``modalities.toml``.
    actions : dict or None
        Action name -> tuple of modalities, if the data defines actions.
    source : str
        Where the data came from.
    layout : str or None
        The layout it was read from (``"generic"``, ``"authors"``,
        ``"objects"``), None for data made in memory.
    """

    modalities: tuple
    counts: dict
    object_ids: list
    labels: np.ndarray | None = None
    settings: dict = dataclasses.field(default_factory=dict)
    actions: dict | None = None
    source: str = "<memory>"
    layout: str | None = None

    def __post_init__(self):
        self.source = str(self.source)
        src = self.source
        if isinstance(self.modalities, str) or not isinstance(self.modalities, (tuple, list)):
            raise _error("modalities must be a tuple of names", path=src)
        mods = tuple(check_modality_name(m, error=_error, path=src) for m in self.modalities)
        if not mods:
            raise _error("a dataset needs at least one modality", path=src)
        if len(set(mods)) != len(mods):
            raise _error(f"a modality is named twice: {list(mods)}", path=src)
        self.modalities = mods
        if not isinstance(self.counts, Mapping):
            raise _error("counts must map modality names to (objects x bins) arrays", path=src)
        counts = {}
        n = None
        for m in mods:
            if m not in self.counts:
                raise _error("no counts given", path=src, modality=m)
            arr = _as_count_matrix(self.counts[m], path=src, modality=m)
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise _error(f"has {arr.shape[0]} objects where {mods[0]!r} has {n}", path=src, modality=m)
            counts[m] = arr
        extra = set(self.counts) - set(mods)
        if extra:
            raise _error(f"counts given for unknown modalities {sorted(map(str, extra))}", path=src)
        if n == 0:
            raise _error("has no objects", path=src)
        self.counts = counts
        self.object_ids = _check_ids(self.object_ids, n, src)
        if self.labels is not None:
            self.labels = _check_labels(self.labels, n, src)
        total = sum(self.counts[m].sum(axis=1) for m in mods)
        empty = np.flatnonzero(total == 0)
        if empty.size:
            raise _error(
                f"object {self.object_ids[empty[0]]!r} is empty: it has no counts in any modality",
                path=src,
                row=int(empty[0]) + 1,
            )
        self.settings = _check_settings(self.settings, mods, src)
        self.actions = _check_actions(self.actions, mods, src)

    @property
    def n_objects(self) -> int:
        """Number of objects J."""
        return len(self.object_ids)

    @property
    def dims(self) -> dict:
        """Modality name -> number of bins d_m."""
        return {m: int(self.counts[m].shape[1]) for m in self.modalities}

    @property
    def missing(self) -> list:
        """The ``(object_id, modality)`` pairs not observed (a row of zeros), objects in order."""
        zero = {m: ~self.counts[m].any(axis=1) for m in self.modalities}
        return [(o, m) for j, o in enumerate(self.object_ids) for m in self.modalities if zero[m][j]]

    def observed_modalities(self, j: int) -> tuple:
        """The modalities observed for object ``j`` (those with a count > 0), in order."""
        j = check_int("object index j", j, minimum=0, maximum=self.n_objects - 1)
        return tuple(m for m in self.modalities if self.counts[m][j].any())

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
                raise _error(f"unknown modality; the data has {list(self.modalities)}", modality=m)
        return Dataset(
            modalities=mods,
            counts={m: self.counts[m][idx] for m in mods},
            object_ids=[self.object_ids[i] for i in idx],
            labels=None if self.labels is None else self.labels[idx],
            settings={m: dict(v) for m, v in self.settings.items() if m in mods},
            actions=None,
            source=self.source,
            layout=self.layout,
        )

    def resampled(self, n_per_modality: Mapping[str, int], random_state=None) -> "Dataset":
        """A copy whose histograms are resampled to fixed totals (see :func:`resample_counts`)."""
        rng = check_random_state(random_state)
        counts = {}
        for m in self.modalities:
            if m in n_per_modality and n_per_modality[m] is not None:
                counts[m] = resample_counts(self.counts[m], n_per_modality[m], rng)
            else:
                counts[m] = self.counts[m].copy()
        return dataclasses.replace(self, counts=counts)


def _check_labels(labels, n: int, source) -> np.ndarray:
    try:
        lab = np.asarray(labels)
    except (ValueError, TypeError):
        raise _error(f"labels must be {n} integers", path=source) from None
    if lab.shape != (n,) or not np.issubdtype(lab.dtype, np.integer):
        raise _error(f"labels must be {n} integers (-1 = none), got shape {lab.shape} of {lab.dtype}", path=source)
    bad = np.flatnonzero((lab < -1) | (lab > MAX_COUNT))
    if bad.size:
        raise _error(f"label {lab[bad[0]]} is out of range (-1 = none, else 0..{MAX_COUNT})", path=source, row=int(bad[0]) + 1)
    return lab.astype(np.int64)


def _check_setting(name: str, value, path, modality):
    try:
        if name in ("resample", "variables"):
            return check_int(name, value, minimum=1, maximum=MAX_RESAMPLE)
        return check_positive(name, value, maximum=MAX_SETTING)
    except InputError as exc:
        raise _error(str(exc), path=path, modality=modality) from None


def _check_settings(settings, modalities, source) -> dict:
    if settings is None:
        return {}
    if not isinstance(settings, Mapping):
        raise _error("settings must map modality names to {weight, alpha0, resample, variables}", path=source)
    out = {}
    for m, entry in settings.items():
        if m not in modalities:
            raise _error(f"settings for unknown modality; the data has {list(modalities)}", path=source, modality=m)
        if not isinstance(entry, Mapping):
            raise _error("settings must be a table", path=source, modality=m)
        checked = {}
        for name, v in entry.items():
            if name not in _SETTINGS:
                raise _error(f"unknown setting {name!r} (known: weight, alpha0, resample, variables)", path=source,
                             modality=m)
            checked[name] = _check_setting(name, v, source, m)
        out[m] = checked
    return out


def _check_actions(actions, modalities, source):
    """``None`` or an empty mapping: None; else the actions, checked (every modality known, none twice in one action)."""
    if actions is None or (isinstance(actions, Mapping) and not actions):
        return None
    if not isinstance(actions, Mapping):
        raise _error("actions must map action names to the modalities they yield", path=source)
    for a, mods in actions.items():
        check_name("action name", a, error=_error, path=source)
        if not isinstance(mods, str):
            try:
                mods = list(mods)
            except TypeError:
                raise _error(f"action {a!r} must yield a list of modality names, got {mods!r}", path=source) from None
            for m in mods:
                if not isinstance(m, str):
                    raise _error(f"action {a!r}: modality names must be strings, got {m!r}", path=source)
    return normalize_actions(actions, modalities, source=printable(source), error=DataError)


# ---------------------------------------------------------------------------
# Counts
# ---------------------------------------------------------------------------


def resample_counts(counts, n: int, random_state=None) -> np.ndarray:
    """Resample histograms to ``n`` features each, as the paper does.

    Each non-empty row h is replaced by a draw from Multinomial(n, h / sum(h));
    an all-zero row (modality not observed) stays zero.

    Parameters
    ----------
    counts : array_like of shape (d,) or (J, d)
        Non-negative counts (checked like :class:`Dataset` counts).
    n : int
        The total each histogram is resampled to, in ``0 .. MAX_RESAMPLE``.
    random_state : None, int or numpy.random.Generator
    """
    try:
        n = check_int("resample count", n, minimum=0, maximum=MAX_RESAMPLE)
    except InputError as exc:
        raise DataError(str(exc).replace("an integer >= 0", "must be >= 0")) from None
    rng = check_random_state(random_state)
    arr = _to_array(counts)
    one = arr.ndim == 1
    arr = _as_count_matrix(np.atleast_2d(arr)).astype(np.float64)
    out = np.zeros(arr.shape, dtype=np.int64)
    tot = arr.sum(axis=1)
    for j in np.flatnonzero(tot > 0):
        out[j] = rng.multinomial(n, arr[j] / tot[j])
    return out[0] if one else out


def _to_array(arr, path=None, modality=None) -> np.ndarray:
    try:
        return np.asarray(arr)
    except (ValueError, TypeError):
        raise _error("counts are ragged or not numbers (rows of different lengths?)", path=path, modality=modality) from None


def _first(mask) -> tuple:
    r, c = np.argwhere(mask)[0]
    return int(r) + 1, int(c) + 1


def _as_count_matrix(arr, path=None, modality=None) -> np.ndarray:
    """Check a 2-D array of counts: numbers, finite, integer, >= 0, each and each row total <= MAX_COUNT."""
    a = _to_array(arr, path, modality)
    if a.ndim != 2:
        raise _error(f"counts must be a 2-D (objects x bins) array, got shape {a.shape}", path=path, modality=modality)
    if a.shape[1] == 0:
        raise _error("has no bins", path=path, modality=modality)
    if a.dtype.kind == "O":
        for r, c in np.ndindex(a.shape):
            x = a[r, c]
            if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
                raise _error(f"column {c + 1}: {x!r} is not a count", path=path, row=r + 1, modality=modality)
        a = np.array(a, dtype=np.float64)
    if a.dtype.kind not in "iuf":
        raise _error(f"counts must be numbers, got dtype {a.dtype}", path=path, modality=modality)
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        if bad.any():
            r, c = _first(bad)
            raise _error(f"column {c}: contains NaN or infinite values", path=path, row=r, modality=modality)
        nonint = a != np.round(a)
        if nonint.any():
            r, c = _first(nonint)
            raise _error(f"column {c}: contains non-integer counts ({a[r - 1, c - 1]!r})", path=path, row=r, modality=modality)
    if a.dtype.kind != "u":
        neg = a < 0
        if neg.any():
            r, c = _first(neg)
            raise _error(f"column {c}: contains negative counts ({a[r - 1, c - 1]})", path=path, row=r, modality=modality)
    big = a > MAX_COUNT
    if big.any():
        r, c = _first(big)
        raise _error(
            f"column {c}: count {a[r - 1, c - 1]:g} exceeds the maximum {MAX_COUNT} (MAX_COUNT)",
            path=path, row=r, modality=modality,
        )
    out = a.astype(np.int64)
    tot = out.sum(axis=1)  # each count <= 2**31 - 1: no wrap-around below 2**32 bins
    over = np.flatnonzero(tot > MAX_COUNT)
    if over.size:
        r = int(over[0])
        c = int(np.flatnonzero(np.cumsum(out[r]) > MAX_COUNT)[0]) + 1
        raise _error(
            f"the counts up to column {c} sum to more than {MAX_COUNT}, the maximum total of one object "
            "in one modality (MAX_COUNT)",
            path=path, row=r + 1, modality=modality,
        )
    return out


def validate_observation(observation: Mapping, dims: Mapping[str, int], source=None) -> dict:
    """Check a new object's observation (modality -> (d_m,) counts) against a model's modalities.

    Returns a dict of int64 arrays. Raises :class:`DataError` on an unknown
    modality, a wrong number of bins, bad counts (not numbers, booleans,
    non-finite, non-integer, negative, a count or total above
    :data:`MAX_COUNT`), or an object with no counts.
    """
    if not isinstance(observation, Mapping):
        raise _error("an observation must map modality names to count vectors", path=source)
    if not isinstance(dims, Mapping):
        raise _error("dims must map modality names to numbers of bins", path=source)
    out = {}
    for m, v in observation.items():
        if m not in dims:
            raise _error(f"unknown modality; the model has {list(dims)}", path=source, modality=m)
        a = _to_array(v, source, m)
        if a.ndim == 2 and a.shape[0] == 1:
            a = a[0]
        if a.ndim != 1:
            raise _error(f"expected one histogram of {dims[m]} bins, got shape {a.shape}", path=source, modality=m)
        if a.shape[0] != dims[m]:
            raise _error(f"has {a.shape[0]} bins, the model expects {dims[m]}", path=source, modality=m)
        out[m] = _as_count_matrix(a[None, :], path=source, modality=m)[0]
    if not out or all(v.sum() == 0 for v in out.values()):
        raise _error("the object is empty: no counts in any modality", path=source)
    return out


# ---------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------


def _parse_count(tok: str, path, row, modality, col) -> int:
    where = dict(path=path, row=row, modality=modality)
    if _INT_TOKEN.match(tok):
        if len(tok.lstrip("+-").lstrip("0")) > 10:
            raise _error(f"column {col}: count {_show(tok)} exceeds the maximum {MAX_COUNT} (MAX_COUNT)", **where)
        val = int(tok)
    elif _FLOAT_TOKEN.match(tok):
        f = float(tok)
        if not np.isfinite(f):
            raise _error(f"column {col}: count {_show(tok)} exceeds the maximum {MAX_COUNT} (MAX_COUNT)", **where)
        if f != int(f):
            raise _error(f"column {col}: {_show(tok)} is not an integer count", **where)
        val = int(f)
    elif _NONFINITE_TOKEN.match(tok):
        raise _error(f"column {col}: {_show(tok)} is not a finite count", **where)
    else:
        raise _error(f"column {col}: {_show(tok)} is not a number", **where)
    if val < 0:
        raise _error(f"column {col}: negative count {val}", **where)
    if val > MAX_COUNT:
        raise _error(f"column {col}: count {_show(tok)} exceeds the maximum {MAX_COUNT} (MAX_COUNT)", **where)
    return val


def read_count_matrix(path, modality: str | None = None, n_bins: int | None = None) -> np.ndarray:
    """Read a count matrix from a text file (rows = histograms).

    Values are separated by commas and/or whitespace. Blank rows (empty, or
    only separators such as ``,,,,``) at the end of the file are ignored;
    a blank row followed by data is an error, as are ragged rows, negative,
    non-integer or non-finite values, a count or a row total above
    :data:`MAX_COUNT`, a file that is not UTF-8 text, a directory, a broken
    symbolic link or a special file.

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
    text = _read_text(path, modality)
    rows: list[list[int]] = []
    width = n_bins
    for lineno, toks in _data_rows(text, path, modality):
        vals = [_parse_count(t, path, lineno, modality, c + 1) for c, t in enumerate(toks)]
        if width is None:
            width = len(vals)
        elif len(vals) != width:
            what = "expected" if n_bins is not None else "the first row has"
            raise _error(f"has {len(vals)} values, {what} {width} bins", path=path, row=lineno, modality=modality)
        total = 0
        for c, v in enumerate(vals):
            total += v
            if total > MAX_COUNT:
                raise _error(
                    f"the counts up to column {c + 1} sum to more than {MAX_COUNT}, the maximum total of one "
                    "object in one modality (MAX_COUNT)",
                    path=path, row=lineno, modality=modality,
                )
        rows.append(vals)
    if not rows:
        raise _error("holds no data rows", path=path, modality=modality)
    return np.asarray(rows, dtype=np.int64)


def _read_labels(path: Path) -> np.ndarray:
    vals = []
    blank = None
    for lineno, line in enumerate(_lines(_read_text(path)), start=1):
        s = line.strip().strip(",").strip()
        if not s:
            blank = blank or lineno
            continue
        if blank is not None:
            raise _error(f"blank row {blank} between labels", path=path, row=lineno)
        if not _INT_TOKEN.match(s):
            raise _error(f"{_show(s)} is not an integer label", path=path, row=lineno)
        v = int(s) if len(s) <= 12 else MAX_COUNT + 1
        if v < -1 or v > MAX_COUNT:
            raise _error(f"label {_show(s)} is out of range (-1 = none, else 0..{MAX_COUNT})", path=path, row=lineno)
        vals.append(v)
    return np.asarray(vals, dtype=np.int64)


#: The largest ``modalities.toml`` read (bytes), and the deepest nesting of its arrays and tables: settings are
#: numbers in a table per modality, so anything deeper is refused before the TOML parser recurses into it.
MAX_SETTINGS_BYTES = 1 << 20
MAX_SETTINGS_DEPTH = 8
_TOML_OPEN = frozenset("[{")


def _toml_depth(text: str) -> int:
    """An upper bound of the nesting of arrays / inline tables in TOML ``text`` (brackets outside strings and
    comments; a table header ``[a]`` / ``[[a]]`` counts as 1 or 2): cheap and never recursive."""
    depth = deepest = 0
    i, n = 0, len(text)
    while i < n:
        ch = text[i]
        if ch in "\"'":
            q = text[i:i + 3] if text[i:i + 3] in ('"""', "'''") else ch
            j = i + len(q)
            while j < n:
                if q[0] == '"' and text[j] == "\\":
                    j += 2
                    continue
                if text.startswith(q, j):
                    break
                if len(q) == 1 and text[j] == "\n":
                    break
                j += 1
            i = j + len(q)
            continue
        if ch == "#":
            j = text.find("\n", i)
            i = n if j < 0 else j
            continue
        if ch in _TOML_OPEN:
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(depth - 1, 0)
        i += 1
    return deepest


def _parse_toml(path: Path) -> dict:
    """The TOML document of ``path`` (``modalities.toml``), its size and nesting bounded first: one DataError."""
    if _kind(path) == "file":
        try:
            size = path.stat().st_size
        except OSError:
            size = 0
        if size > MAX_SETTINGS_BYTES:
            raise _error(f"is {size} bytes, more than the {MAX_SETTINGS_BYTES} a settings file may hold", path=path)
    text = _read_text(path)
    if len(text) > MAX_SETTINGS_BYTES:
        raise _error(f"is longer than the {MAX_SETTINGS_BYTES} characters a settings file may hold", path=path)
    depth = _toml_depth(text)
    if depth > MAX_SETTINGS_DEPTH:
        raise _error(f"nests arrays or tables {depth} deep, more than the {MAX_SETTINGS_DEPTH} allowed (settings are "
                     "numbers in one table per modality)", path=path)
    try:
        conf = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _error(f"not valid TOML: {exc}", path=path) from None
    except RecursionError:
        raise _error(f"nests arrays or tables too deeply (more than {MAX_SETTINGS_DEPTH} levels allowed)",
                     path=path) from None
    return conf


def _declared_layout(conf: dict, path) -> str | None:
    """The ``layout = "generic"`` line of a ``modalities.toml`` (written by ``mhdp bof transform``), or None."""
    val = conf.get("layout")
    if val is None:
        return None
    if val != "generic":
        raise _error(f"layout = {_show(str(val))}: a folder holding modalities.toml is in the generic layout; write "
                     "layout = \"generic\" or leave it out", path=path)
    return val


def _read_settings(path: Path, modalities) -> tuple:
    conf = _parse_toml(path)
    _declared_layout(conf, path)
    settings = {}
    actions = None
    for key, val in conf.items():
        if key == "layout":  # checked above (no modality is named so)
            continue
        if key == "actions":
            if "actions" in modalities:
                raise _error("a modality named 'actions' clashes with the [actions] table", path=path)
            if not isinstance(val, dict):
                raise _error("[actions] must be a table of action = [modalities]", path=path)
            actions = val
            continue
        if key not in modalities:
            raise _error(f"settings for unknown modality; the data has {list(modalities)}", path=path, modality=key)
        if not isinstance(val, dict):
            raise _error("settings must be a table", path=path, modality=key)
        settings[key] = val
    return _check_settings(settings, modalities, path), _check_actions(actions, modalities, path)


# ---------------------------------------------------------------------------
# Layouts
# ---------------------------------------------------------------------------

_GENERIC_HELP = "<modality>.csv, labels.csv, modalities.toml, objects.txt"
_IGNORED_HELP = "hidden files and README*, LICENSE*, COPYING* are ignored"


def _names(names, limit: int = 6) -> str:
    shown = ", ".join(printable(n) for n in names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _scan(root: Path) -> list:
    """The entries of a folder as ``(name, path, kind)``, sorted, ignored names left out."""
    try:
        names = sorted(os.listdir(root))
    except OSError as exc:
        raise _error(f"cannot list the folder: {exc.strerror}", path=root) from None
    return [(n, root / n, _kind(root / n)) for n in names if not _IGNORED.match(n)]


def _classify(entries) -> dict:
    """Entries by the layout their names fit: training (``<m>data.csv``), objects, generic csv, side files, other."""
    out = {"training": [], "objects": [], "csv": [], "side": [], "other": []}
    for n, _, k in entries:
        if k == "dir" and n not in _SIDE_FILES and not n.endswith((".csv", ".txt")):
            out["other"].append(n + "/")  # a directory named like a data file is named by its reader
        elif n in _SIDE_FILES:
            out["side"].append(n)
        elif _AUTHORS_TRAIN.match(n):
            out["training"].append(n)
        elif _OBJECT_FILE.match(n):
            out["objects"].append(n)
        elif n.endswith(".csv"):
            out["csv"].append(n)
        else:
            out["other"].append(n)
    return out


def _refuse_mixture(root, c) -> DataError:
    parts = []
    if c["training"]:
        parts.append(f"the authors' training files ({_names(c['training'])})")
    if c["objects"]:
        parts.append(f"object files <object>_<modality>.csv ({_names(c['objects'])})")
    if c["csv"] or c["side"]:
        parts.append(f"generic-layout files ({_names(c['csv'] + c['side'])})")
    return _error(
        "cannot tell the layout: the folder holds " + " and ".join(parts)
        + "; pass layout='generic', 'authors' or 'objects' (CLI: --layout) to say which, or move the other files",
        path=root,
    )


def _marked_generic(root: Path, entries) -> bool:
    """True when the folder's ``modalities.toml`` says ``layout = "generic"`` (the folders mhdp writes)."""
    if not any(n == "modalities.toml" and k == "file" for n, _, k in entries):
        return False
    return _declared_layout(_parse_toml(root / "modalities.toml"), root / "modalities.toml") == "generic"


def _detect(root: Path, entries) -> str:
    """The layout of a folder: ``"root"``, ``"training"``, ``"objects"`` or ``"generic"``; refuses any mixture."""
    names = [n for n, _, _ in entries]
    dirs = {n for n, _, k in entries if k == "dir"}
    if dirs & {"training", "test"}:
        others = [n for n in names if n not in ("training", "test")]
        if others:
            raise _error(
                f"cannot tell the layout: the folder holds training/ or test/ (the authors' layout) and also "
                f"{_names(others)}; pass layout='generic', 'authors' or 'objects' (CLI: --layout), "
                "or move the other files",
                path=root,
            )
        return "root"
    c = _classify(entries)
    if c["other"]:
        raise _error(
            f"{_names(c['other'])}: not part of any layout (generic: {_GENERIC_HELP}; authors: training/, test/, "
            f"<m>data.csv, <object>_<m>.csv; objects: <object>_<m>.csv; {_IGNORED_HELP})",
            path=root,
        )
    if c["training"] and not (c["objects"] or c["csv"] or c["side"]):
        return "training"
    if c["objects"] and not (c["training"] or c["csv"] or c["side"]):
        return "objects"
    if not c["training"] and not c["objects"]:
        return "generic"
    raise _refuse_mixture(root, c)


def _authors_kind(root: Path, entries) -> str:
    dirs = {n for n, _, k in entries if k == "dir"}
    if dirs & {"training", "test"}:
        others = [n for n, _, _ in entries if n not in ("training", "test")]
        if others:
            raise _error(
                f"unexpected in the authors' root folder, which holds training/ and test/ ({_IGNORED_HELP}): "
                f"{_names(others)}",
                path=root,
            )
        return "root"
    c = _classify(entries)
    # the readers refuse every other file, naming it
    if c["training"] and not c["objects"]:
        return "training"
    if c["objects"] and not c["training"]:
        return "test"
    raise _error(
        "not the authors' layout: a folder holds either training files <m>data.csv or test files "
        f"<object>_<m>.csv ({_IGNORED_HELP}), this one holds "
        + (_names(c["training"] + c["objects"] + c["csv"] + c["side"] + c["other"]) or "nothing"),
        path=root,
    )


def _check_dims(dims, root):
    if dims is None:
        return None
    if not isinstance(dims, Mapping) or not dims:
        raise _error("dims must map modality names to numbers of bins", path=root)
    out = {}
    for m, d in dims.items():
        try:
            out[check_modality_name(m)] = check_int(f"dims[{m!r}]", d, minimum=1)
        except InputError as exc:
            raise _error(str(exc), path=root) from None
    return out


def _known(m, p, dims):
    if dims is not None and m not in dims:
        raise _error(f"unknown modality; the model has {list(dims)}", path=p, modality=m)


def _fill_absent(counts: dict, n: int, dims, ids) -> list:
    """Zero columns for the modalities of ``dims`` without any file; the (object, modality) pairs filled."""
    filled = []
    if dims is None:
        return filled
    for m, d in dims.items():
        if m not in counts:
            counts[m] = np.zeros((n, d), dtype=np.int64)
            filled.extend((o, m) for o in ids)
    return filled


def _load_generic(root: Path, entries, dims) -> tuple:
    c = _classify(entries)
    csvs = sorted(n for n in c["training"] + c["objects"] + c["csv"] if n.endswith(".csv"))
    bad = c["other"] + [n for n in c["objects"] if not n.endswith(".csv")]
    if bad:
        raise _error(f"unexpected in the generic layout ({_GENERIC_HELP}; {_IGNORED_HELP}): {_names(bad)}", path=root)
    if not csvs:
        raise _error("no <modality>.csv files found", path=root)
    counts = {}
    n = first = None
    for name in csvs:
        p = root / name
        m = check_modality_name(name[: -len(".csv")], error=_error, path=p)
        _known(m, p, dims)
        counts[m] = read_count_matrix(p, modality=m, n_bins=None if dims is None else dims[m])
        if n is None:
            n, first = counts[m].shape[0], m
        elif counts[m].shape[0] != n:
            raise _error(f"has {counts[m].shape[0]} rows (objects) where {first}.csv has {n}", path=p, modality=m)
    mods = tuple(counts) if dims is None else tuple(dims)
    labels = None
    if "labels.csv" in c["side"]:
        lp = root / "labels.csv"
        labels = _read_labels(lp)
        if labels.shape[0] != n:
            raise _error(f"has {labels.shape[0]} labels for {n} objects", path=lp)
    ids = default_object_ids(n)
    if "objects.txt" in c["side"]:
        op = root / "objects.txt"
        raw, rows = _read_object_ids(op)
        ids = _check_ids(raw, len(raw), op, rows_from=rows)
        if len(ids) != n:
            raise _error(f"names {len(ids)} objects, the data has {n}", path=op)
    filled = _fill_absent(counts, n, dims, ids)
    settings, actions = {}, None
    if "modalities.toml" in c["side"]:
        settings, actions = _read_settings(root / "modalities.toml", mods)
    ds = Dataset(mods, counts, ids, labels, settings, actions, source=str(root), layout="generic")
    return ds, filled


def _load_authors_training(root: Path, entries, dims) -> tuple:
    c = _classify(entries)
    bad = c["objects"] + c["csv"] + c["side"] + c["other"]
    if bad:
        raise _error(
            f"unexpected in the authors' training folder, which holds <m>data.csv files ({_IGNORED_HELP}): "
            f"{_names(bad)}",
            path=root,
        )
    if not c["training"]:
        raise _error("no <m>data.csv files found (the authors' training layout)", path=root)
    found = {_AUTHORS_TRAIN.match(n).group("m"): root / n for n in c["training"]}
    if dims is None:
        mods = tuple([m for m in PAPER_MODALITIES if m in found] + sorted(set(found) - set(PAPER_MODALITIES)))
    else:
        mods = tuple(dims)
    counts = {}
    n = first = None
    for m in [m for m in mods if m in found] + sorted(set(found) - set(mods)):
        _known(m, found[m], dims)
        counts[m] = read_count_matrix(found[m], modality=m, n_bins=None if dims is None else dims[m])
        if n is None:
            n, first = counts[m].shape[0], m
        elif counts[m].shape[0] != n:
            raise _error(f"has {counts[m].shape[0]} rows where {first}data.csv has {n}", path=found[m], modality=m)
    ids = default_object_ids(n)
    filled = _fill_absent(counts, n, dims, ids)
    return Dataset(mods, counts, ids, None, {}, None, source=str(root), layout="authors"), filled


def _group_object_files(paths: Sequence[Path]) -> dict:
    groups: dict = {}
    for p in paths:
        mt = _OBJECT_FILE.match(p.name)
        if not mt:
            raise _error("an object file must be named <object>_<modality>.csv", path=p)
        obj = check_name("object id", mt.group("obj"), error=_error, path=p)
        m = mt.group("m")
        g = groups.setdefault(obj, {})
        if m in g:
            raise _error(f"given twice for the same object (also {printable(g[m])})", path=p, modality=m)
        g[m] = p
    return groups


def _read_object_files(files: Mapping[str, Path], dims: Mapping[str, int] | None = None) -> dict:
    obs = {}
    for m, p in files.items():
        _known(m, p, dims)
        mat = read_count_matrix(p, modality=m, n_bins=None if dims is None else dims[m])
        if mat.shape[0] != 1:
            raise _error(f"holds {mat.shape[0]} histograms, an object file holds one", path=p, modality=m)
        obs[m] = mat[0]
    return obs


def _load_objects(root: Path, entries, dims, layout: str) -> tuple:
    c = _classify(entries)
    bad = c["training"] + c["csv"] + c["side"] + c["other"]
    if bad:
        what = "the authors' test folder" if layout == "authors" else "an object-files folder"
        raise _error(
            f"unexpected in {what}, which holds <object>_<modality>.csv files ({_IGNORED_HELP}): {_names(bad)}",
            path=root,
        )
    if not c["objects"]:
        raise _error("no <object>_<modality>.csv files found", path=root)
    groups = _group_object_files([root / n for n in c["objects"]])
    seen = set()
    for g in groups.values():
        seen |= set(g)
    if dims is None:
        mods = tuple([m for m in PAPER_MODALITIES if m in seen] + sorted(seen - set(PAPER_MODALITIES)))
    else:
        mods = tuple(dims)
    obs = {}
    bins = dict(dims or {})
    for obj in sorted(groups):
        o = _read_object_files(groups[obj], dims)
        for m, v in o.items():
            if m in bins and bins[m] != v.shape[0]:
                raise _error(f"has {v.shape[0]} bins where other objects have {bins[m]}", path=groups[obj][m], modality=m)
            bins[m] = v.shape[0]
        obs[obj] = o
    ids = sorted(obs)
    counts = {m: np.zeros((len(ids), bins[m]), dtype=np.int64) for m in mods}
    filled = []
    for j, obj in enumerate(ids):
        for m in mods:
            if m in obs[obj]:
                counts[m][j] = obs[obj][m]
            else:
                filled.append((obj, m))
    return Dataset(mods, counts, ids, None, {}, None, source=str(root), layout=layout), filled


def _warn_missing(root, filled) -> None:
    by_obj: dict = {}
    for o, m in filled:
        by_obj.setdefault(o, []).append(m)
    items = [f"{printable(o)} ({', '.join(ms)})" for o, ms in by_obj.items()]
    shown = "; ".join(items[:10]) + (f"; and {len(items) - 10} more objects" if len(items) > 10 else "")
    warnings.warn(
        f"{printable(root)}: no file for {len(filled)} (object, modality) pair(s), treated as not observed "
        f"(zero counts, listed in Dataset.missing): {shown}",
        MissingModalityWarning,
        stacklevel=3,
    )


def load_dataset(path, split: str | None = None, layout: str = "auto", *, dims: Mapping[str, int] | None = None) -> Dataset:
    """Load a dataset from a directory in the generic, the authors' or the object-file layout.

    Parameters
    ----------
    path : path-like
        A generic-layout directory; the authors' root (holding ``training/``
        and ``test/``) or one of these folders; or a folder of object files.
    split : {None, "training", "test"}
        Which part of the authors' root to read (None: ``training``). Given
        with the authors' ``training/`` or ``test/`` folder itself, it must
        name that folder's kind; it is ignored by the other layouts.
    layout : {"auto", "generic", "authors", "objects"}
        How to read the folder (see the module docstring). ``"auto"``
        recognises the layout from the file names and refuses any mixture of
        layouts, naming the files.
    dims : mapping of str to int, optional
        The modalities and bins the data must have (e.g. a model's ``dims_``):
        every file is checked against them (a file of another modality or
        with other bins is an error naming it), the dataset has exactly these
        modalities in this order, and a modality without any file becomes
        zero counts (not observed).

    Returns
    -------
    Dataset
        Objects lacking a file for some modality (object files, or with
        ``dims``) have zero counts there, are listed in :attr:`Dataset.missing`,
        and one :class:`MissingModalityWarning` names them.

    Raises
    ------
    DataError
        Naming the file (and row, column and modality where they apply).
    """
    root = Path(path)
    if not isinstance(layout, str) or layout not in LAYOUTS:
        raise _error(f"layout must be one of {', '.join(LAYOUTS)}; got {layout!r}", path=root)
    if split is not None and split not in ("training", "test"):
        raise _error(f"split must be 'training' or 'test', got {split!r}", path=root)
    if not root.exists() and not root.is_symlink():
        raise _error("no such directory", path=root)
    if _kind(root) != "dir":
        raise _error("a dataset is a directory (see the README for its layout)", path=root)
    dims = _check_dims(dims, root)
    entries = _scan(root)
    if layout == "auto" and _marked_generic(root, entries):
        kind = "generic"  # the folder says so: mhdp bof transform's folders, whatever their file names
    elif layout == "auto":
        kind = _detect(root, entries)
    elif layout == "authors":
        kind = _authors_kind(root, entries)
    else:
        kind = layout
    if kind == "root":
        which = split or "training"
        if not any(n == which and k == "dir" for n, _, k in entries):
            raise _error(f"no {which}/ folder", path=root)
        root = root / which
        entries = _scan(root)
        kind = which
    elif kind in ("training", "test") and split is not None and split != kind:
        raise _error(f"split={split!r} was asked for, but this is the authors' {kind} folder", path=root)
    if kind == "training":
        ds, filled = _load_authors_training(root, entries, dims)
    elif kind == "test":
        ds, filled = _load_objects(root, entries, dims, "authors")
    elif kind == "objects":
        try:
            ds, filled = _load_objects(root, entries, dims, "objects")
        except DataError as exc:
            if layout != "auto" or "an object file holds one" not in str(exc):
                raise
            hint = DataError(
                f"{exc}; read as object files <object>_<modality>.csv from their names: if the folder is in the "
                "generic layout (rows = objects), pass layout='generic' (CLI: --layout)"
            )
            hint.path, hint.row, hint.modality = exc.path, exc.row, exc.modality
            raise hint from None
    else:
        ds, filled = _load_generic(root, entries, dims)
    if filled:
        _warn_missing(root, filled)
    return ds


def load_object(paths, dims: Mapping[str, int] | None = None) -> tuple:
    """Load one new object: histogram files ``<name>_<modality>.csv`` or a directory.

    A directory holds one ``<modality>.csv`` file with one row each. Returns
    ``(name, observation)``; with ``dims`` the modalities and bins are checked.
    """
    objs = load_objects(paths if isinstance(paths, (list, tuple)) else [paths], dims)
    if len(objs) != 1:
        raise _error(f"expected one object, the files hold {len(objs)}: {[printable(o) for o, _ in objs]}")
    return objs[0]


def load_objects(paths: Sequence, dims: Mapping[str, int] | None = None) -> list:
    """Load several objects from files and/or directories; see :func:`load_object`.

    Files are grouped by their name before the last underscore; each directory
    is one object (it holds ``<modality>.csv`` files only; hidden and README*,
    LICENSE*, COPYING* files are ignored). Object names must be distinct.
    Returns a list of ``(name, observation)``.
    """
    if dims is not None:
        dims = _check_dims(dims, None)
    out = []
    where = {}
    files = []
    for p in map(Path, paths):
        if _kind(p) == "dir":
            entries = _scan(p)
            bad = [n + "/" if k == "dir" else n for n, _, k in entries if k == "dir" or not n.endswith(".csv")]
            if bad:
                raise _error(f"unexpected in an object directory, which holds <modality>.csv files: {_names(bad)}", path=p)
            if not entries:
                raise _error("holds no <modality>.csv file", path=p)
            fs = {check_modality_name(n[:-4], error=_error, path=q): q for n, q, _ in entries}
            name = check_name("object id", p.resolve().name if p.name in ("", ".", "..") else p.name, error=_error, path=p)
            obs = _read_object_files(fs, dims)
            out.append((name, validate_observation(obs, dims or {m: v.shape[0] for m, v in obs.items()}, source=p)))
            where.setdefault(name, []).append(str(p))
        else:
            files.append(p)
    for name, g in _group_object_files(files).items():
        obs = _read_object_files(g, dims)
        src = ", ".join(printable(q) for q in g.values())
        out.append((name, validate_observation(obs, dims or {m: v.shape[0] for m, v in obs.items()}, source=src)))
        where.setdefault(name, []).append(src)
    for name, srcs in where.items():
        if len(srcs) > 1:
            raise _error(f"two objects are named {name!r}: {srcs[0]} and {srcs[1]}", path=srcs[1])
    return out
