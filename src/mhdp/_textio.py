"""Reading text tables: the file, row and object-id primitives of the data readers.

Private module, shared by :mod:`mhdp.data` (count matrices and dataset
folders) and :mod:`mhdp.rawdata` (raw feature tables): a file is read as UTF-8
text (a BOM dropped) after checking it is a regular file; its rows are split
on commas and/or whitespace, blank rows at the end ignored and a blank row or
an empty field between data rows refused; ``objects.txt`` gives one object id
per line. Every problem is a :class:`mhdp.errors.DataError` naming the file,
row and modality.
"""

from __future__ import annotations

import errno
import re
import stat
from collections.abc import Mapping
from pathlib import Path

from ._validation import check_name, default_object_ids, printable
from .errors import DataError

_SPLIT = re.compile(r"[,\s]+")
_LINES = re.compile(r"\r\n|\r|\n")
_INT_TOKEN = re.compile(r"[+-]?[0-9]+\Z")
_FLOAT_TOKEN = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")
_NONFINITE_TOKEN = re.compile(r"[+-]?(?:nan|inf|infinity)\Z", re.IGNORECASE)
_IGNORED = re.compile(r"(?:\.|(?:readme|license|licence|copying)(?:\.|$))", re.IGNORECASE)


def _error(message: str, path=None, row=None, modality=None) -> DataError:
    """A DataError whose file name is printable (a file name may hold escape sequences)."""
    return DataError(message, path=None if path is None else printable(str(path)), row=row, modality=modality)


def _show(tok: str) -> str:
    tok = printable(tok)
    return repr(tok if len(tok) <= 40 else tok[:40] + "...")


def _check_ids(ids, n: int, source, rows_from=None) -> list:
    """Object ids: ``n`` distinct names (``None`` gives the defaults). ``rows_from`` names a file's rows."""
    if ids is None:
        return default_object_ids(n)
    try:
        if isinstance(ids, (str, bytes, Mapping)):
            raise TypeError
        ids = list(ids)
    except TypeError:
        raise _error("object ids must be a list of strings", path=source) from None
    out = []
    seen = {}
    for j, o in enumerate(ids):
        rows = rows_from[j] if rows_from is not None else j + 1
        o = check_name("object id", o, error=_error, path=source, row=rows)
        if o in seen:
            raise _error(f"object id {o!r} is given twice, on rows {seen[o]} and {rows}", path=source, row=rows)
        seen[o] = rows
        out.append(o)
    if len(out) != n:
        raise _error(f"{len(out)} object ids for {n} objects", path=source)
    return out


def _kind(p: Path) -> str:
    """``"file"`` or ``"dir"`` (following symbolic links); a DataError for anything else."""
    try:
        st = p.stat()
    except FileNotFoundError:
        if p.is_symlink():
            raise _error("is a broken symbolic link (its target does not exist)", path=p) from None
        raise _error("no such file or directory", path=p) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise _error("is a symbolic link loop", path=p) from None
        raise _error(f"cannot be read: {exc.strerror}", path=p) from None
    if stat.S_ISREG(st.st_mode):
        return "file"
    if stat.S_ISDIR(st.st_mode):
        return "dir"
    raise _error("is not a regular file (a FIFO, socket or device)", path=p)


def _read_text(p: Path, modality=None) -> str:
    """The UTF-8 text of a regular file (a BOM is dropped); a one-line DataError otherwise."""
    if _kind(p) == "dir":
        raise _error("is a directory, expected a file", path=p, modality=modality)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise _error(f"cannot read: {exc.strerror}", path=p, modality=modality) from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _error(f"is not UTF-8 text (invalid byte at offset {exc.start})", path=p, modality=modality) from None


def _lines(text: str) -> list:
    lines = _LINES.split(text)
    if lines and lines[-1] == "":
        lines.pop()
    return lines


def _data_rows(text: str, path, modality):
    """(row number, tokens) of each data row: values split on commas and/or whitespace; trailing blank rows
    (empty, or only separators such as ``,,,,``) dropped; a blank row between data rows or an empty field between
    commas refused (DataError naming the file, row and modality)."""
    blank_at = None
    for lineno, line in enumerate(_lines(text), start=1):
        stripped = line.strip()
        toks = [t for t in _SPLIT.split(stripped) if t != ""]
        if not toks:
            if blank_at is None:
                blank_at = lineno
            continue
        if blank_at is not None:
            raise _error(
                f"blank row {blank_at} between data rows (only trailing blank rows are allowed)",
                path=path, row=lineno, modality=modality,
            )
        if "," in stripped:
            # keep empty fields between commas visible: they are missing values
            fields = [f.strip() for f in stripped.split(",")]
            if any(f == "" for f in fields):
                raise _error(f"empty field in column {fields.index('') + 1}", path=path, row=lineno, modality=modality)
            toks = fields
        yield lineno, toks


def _read_object_ids(path: Path) -> tuple:
    """The ids of ``objects.txt`` (one per line, stripped) and their row numbers."""
    ids, rows = [], []
    blank = None
    for lineno, line in enumerate(_lines(_read_text(path)), start=1):
        s = line.strip()
        if not s:
            blank = blank or lineno
            continue
        if blank is not None:
            raise _error(f"blank row {blank} between object ids", path=path, row=lineno)
        ids.append(s)
        rows.append(lineno)
    return ids, rows
