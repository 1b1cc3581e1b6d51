"""Reading raw feature tables (``mhdp bof``): one row per feature vector, before any codebook.

:func:`read_feature_table` reads one table in long form (rows ``object_id, x1,
..., xD``); :func:`read_feature_folder` reads a folder of them, one
``<modality>.csv`` per modality, with an optional ``objects.txt`` and
``labels.csv``. :class:`mhdp.bof.FeatureEncoder` turns what they return into
the histograms of a :class:`mhdp.data.Dataset`; :mod:`mhdp.data` reads
datasets of counts only.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ._textio import (
    _FLOAT_TOKEN,
    _IGNORED,
    _INT_TOKEN,
    _NONFINITE_TOKEN,
    _SPLIT,
    _check_ids,
    _data_rows,
    _error,
    _kind,
    _lines,
    _read_object_ids,
    _read_text,
    _show,
)
from ._validation import check_modality_name, check_name
from .data import MAX_COUNT
from .errors import DataError

__all__ = ["read_feature_table", "read_feature_folder"]


def read_feature_table(path, modality: str | None = None) -> tuple[list, list, np.ndarray]:
    """Read raw feature vectors in long form: one row ``object_id, x1, ..., xD`` per feature vector.

    An object may have any number of rows (its feature vectors, e.g. the SIFT descriptors of its images), in any
    order. Values are separated by commas and/or whitespace (an id holds neither). Blank rows at the end are
    ignored; a blank row between data rows, an empty field, a ragged row, a value that is not a finite number, an
    empty id or one with control characters is a :class:`~mhdp.errors.DataError` naming the file, row and modality.

    Returns
    -------
    ids : list of str
        The object id of every row.
    rows : list of int
        The file's row number of every row (for messages).
    X : ndarray of shape (rows, D), float64
    """
    path = Path(path)
    text = _read_text(path, modality)
    fast = _feature_rows_fast(text)
    if fast is not None:
        return fast
    return _feature_rows_checked(text, path, modality)


#: What the numeric part of a clean comma-separated feature table may hold (the fast path's precondition).
_NUMERIC_TEXT = re.compile(r"[0-9eE+\-.,\s]*\Z")


def _feature_rows_fast(text: str):
    """:func:`read_feature_table` of a clean comma-separated table, vectorised; None whenever anything is unusual
    (whitespace separators, a blank row inside, an empty or odd field, a bad id, a non-finite value, ragged rows),
    and the row-by-row reader then finds and names the problem."""
    lines = _lines(text)
    while lines and not lines[-1].strip(" \t,"):
        lines.pop()
    if not lines:
        return None
    parts = [ln.split(",", 1) for ln in lines]
    if any(len(p) != 2 for p in parts):
        return None
    rest = [p[1] for p in parts]
    width = rest[0].count(",") + 1
    if any(r.count(",") + 1 != width for r in rest):
        return None
    numeric = ",".join(rest)
    if not _NUMERIC_TEXT.match(numeric):
        return None
    try:
        vals = np.array(numeric.split(","), dtype=np.float64)
    except ValueError:
        return None
    if vals.size != len(lines) * width or not np.isfinite(vals).all():
        return None
    ids = [p[0].strip() for p in parts]
    for oid in set(ids):
        try:
            check_name("object id", oid, error=_error)
        except DataError:
            return None
        if _SPLIT.search(oid):
            return None
    return ids, list(range(1, len(lines) + 1)), vals.reshape(len(lines), width)


def _feature_rows_checked(text: str, path, modality) -> tuple[list, list, np.ndarray]:
    """:func:`read_feature_table` row by row, every value checked (the messages name the file, row and modality)."""
    ids, rows, vals = [], [], []
    width = None
    for lineno, toks in _data_rows(text, path, modality):
        where = dict(path=path, row=lineno, modality=modality)
        if len(toks) < 2:
            raise _error("expected an object id and at least one value", **where)
        oid = check_name("object id", toks[0], error=_error, **where)
        row = []
        for c, tok in enumerate(toks[1:], start=2):
            if _INT_TOKEN.match(tok) or _FLOAT_TOKEN.match(tok):
                v = float(tok)
                if not np.isfinite(v):
                    raise _error(f"column {c}: {_show(tok)} is too large", **where)
            elif _NONFINITE_TOKEN.match(tok):
                raise _error(f"column {c}: {_show(tok)} is not a finite number", **where)
            else:
                raise _error(f"column {c}: {_show(tok)} is not a number", **where)
            row.append(v)
        if width is None:
            width = len(row)
        elif len(row) != width:
            raise _error(f"has {len(row)} values, the first row has {width}", **where)
        ids.append(oid)
        rows.append(lineno)
        vals.append(row)
    if not vals:
        raise _error("holds no data rows", path=path, modality=modality)
    return ids, rows, np.asarray(vals, dtype=np.float64)


def read_feature_folder(root, modalities=None, single_row=()) -> tuple[dict, list, np.ndarray | None]:
    """A folder of raw feature tables (``mhdp bof``): one ``<modality>.csv`` per modality
    (:func:`read_feature_table`), optional ``objects.txt`` (one id per line: the objects and their order) and
    ``labels.csv`` (rows ``object_id, label``; -1 = none). The modalities of ``single_row`` (measurements) take at
    most one row per object; a second one is refused with its file and row.

    Without ``objects.txt`` the objects are taken in the order they first appear, modality by modality. An object
    with no rows in a modality has not been observed in it. ``modalities`` (names) restricts the files read; a
    ``<modality>.csv`` that is not one of them is refused.

    Returns
    -------
    tables : dict of str to dict of str to ndarray
        Modality -> object id -> its (n, D) feature vectors (objects without rows are absent).
    object_ids : list of str
    labels : ndarray of shape (objects,) or None
    """
    root = Path(root)
    if _kind(root) != "dir":
        raise _error("is not a directory of feature tables", path=root)
    files = {}
    for p in sorted(root.iterdir(), key=lambda q: q.name):
        if _IGNORED.match(p.name) or p.name in ("objects.txt", "labels.csv"):
            continue
        if not p.name.endswith(".csv"):
            raise _error("is not a <modality>.csv feature table, objects.txt or labels.csv", path=p)
        files[check_modality_name(p.name[:-4], error=_error, path=p)] = p
    if not files:
        raise _error("holds no <modality>.csv feature table", path=root)
    if modalities is not None:
        extra = sorted(set(files) - set(modalities))
        if extra:
            raise _error(f"unknown modality (known: {', '.join(map(repr, modalities))})", path=files[extra[0]],
                         modality=extra[0])
        order = [m for m in modalities if m in files]
    else:
        order = list(files)
    tables, seen = {}, {}
    for m in order:
        ids, rows, X = read_feature_table(files[m], m)
        groups: dict[str, list] = {}
        for r, oid in enumerate(ids):
            if m in single_row and oid in groups:
                raise _error(f"object {oid!r} has a second row (first on row {rows[groups[oid][0]]}); a modality of "
                             "measurements takes one row per object", path=files[m], row=rows[r], modality=m)
            groups.setdefault(oid, []).append(r)
            seen.setdefault(oid, None)
        tables[m] = {oid: X[idx] for oid, idx in groups.items()}
    if (root / "objects.txt").exists():
        listed, lrows = _read_object_ids(root / "objects.txt")
        object_ids = _check_ids(listed, len(listed), root / "objects.txt", rows_from=lrows)
        known = set(object_ids)
        for m in order:
            stray = next((o for o in tables[m] if o not in known), None)
            if stray is not None:
                raise _error(f"object {stray!r} is not in objects.txt", path=files[m], modality=m)
    else:
        object_ids = list(seen)
    labels = None
    if (root / "labels.csv").exists():
        lp = root / "labels.csv"
        by_id = {}
        for lineno, line in enumerate(_lines(_read_text(lp)), start=1):
            toks = [t for t in _SPLIT.split(line.strip()) if t != ""]
            if not toks:
                continue
            if len(toks) != 2 or not _INT_TOKEN.match(toks[1]) or len(toks[1]) > 12:
                raise _error("expected 'object_id, integer label'", path=lp, row=lineno)
            oid = check_name("object id", toks[0], error=_error, path=lp, row=lineno)
            if oid in by_id:
                raise _error(f"object {oid!r} has two labels", path=lp, row=lineno)
            v = int(toks[1])
            if v < -1 or v > MAX_COUNT:
                raise _error(f"label {v} is out of range (-1 = none, else 0..{MAX_COUNT})", path=lp, row=lineno)
            by_id[oid] = v
        known = set(object_ids)
        stray = next((o for o in by_id if o not in known), None)
        if stray is not None:
            raise _error(f"object {stray!r} has a label but no feature vectors", path=lp)
        labels = np.array([by_id.get(o, -1) for o in object_ids], dtype=np.int64)
    return tables, object_ids, labels
