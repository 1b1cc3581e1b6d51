"""Every check shared by more than one module: numbers, random states, actions, object ids.

Nothing here imports another module of the package but :mod:`mhdp.errors`, so any
module can use it.
"""

from __future__ import annotations

import math
import numbers
from typing import Iterable, Mapping, Sequence

import numpy as np

from .errors import InputError

__all__ = [
    "is_int",
    "is_real",
    "check_int",
    "check_positive",
    "check_real",
    "check_random_state",
    "MAX_PARAMETER",
    "check_known_modalities",
    "per_modality",
    "spawn_seed",
    "default_actions",
    "normalize_actions",
    "remaining_actions",
    "object_id",
    "default_object_ids",
    "UNSAFE_CATEGORIES",
    "unsafe_char",
    "printable",
    "check_name",
    "check_modality_name",
    "MAX_NAME_BYTES",
]


def is_int(x) -> bool:
    """True for Python and numpy integers, False for booleans."""
    return isinstance(x, (numbers.Integral, np.integer)) and not isinstance(x, (bool, np.bool_))


def is_real(x) -> bool:
    """True for real numbers (ints and floats, numpy's too), False for booleans."""
    return isinstance(x, (numbers.Real, np.floating, np.integer)) and not isinstance(x, (bool, np.bool_))


def shown(value) -> str:
    """``value`` for a message: numbers plainly (``1.5``, never ``np.float64(1.5)``), other values as ``repr``."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return f"{value:.12g}"  # 1.5, 2, 1e+09, nan, inf
    return repr(value)


def check_int(name: str, value, minimum: int | None = 0, maximum: int | None = None) -> int:
    """``value`` as an int in ``[minimum, maximum]``, else :class:`InputError` naming ``name``."""
    if not is_int(value):
        raise InputError(f"{name} must be an integer, got {shown(value)}")
    v = int(value)
    if minimum is not None and v < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise InputError(f"{name} must be an integer <= {maximum}, got {v}")
    return v


def check_real(name: str, value, minimum: float | None = None, maximum: float | None = None) -> float:
    """``value`` as a finite float in ``[minimum, maximum]``."""
    if not is_real(value):
        raise InputError(f"{name} must be a number, got {shown(value)}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{name} must be a finite number, got {shown(value)}")
    if minimum is not None and v < minimum:
        raise InputError(f"{name} must be >= {shown(minimum)}, got {shown(v)}")
    if maximum is not None and v > maximum:
        raise InputError(f"{name} must be <= {maximum:g}, got {shown(v)}")
    return v


def check_positive(name: str, value, maximum: float | None = None) -> float:
    """``value`` as a finite float > 0 (and <= ``maximum``)."""
    if not is_real(value):
        raise InputError(f"{name} must be a positive number, got {shown(value)}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be a positive number, got {shown(value)}")
    if maximum is not None and v > maximum:
        raise InputError(f"{name} must be at most {maximum:g}, got {shown(value)}")
    return v


#: Largest accepted lam, gamma, alpha0 and weight (larger values overflow the sampler's products).
MAX_PARAMETER = 1e6
#: Built-in per-modality defaults, used when neither the caller nor ``modalities.toml`` sets them.
MODALITY_DEFAULTS = {"weight": 1.0, "alpha0": 2.0}


def check_known_modalities(name, value, mods) -> None:
    """A per-modality dict ``value`` of setting ``name`` names only modalities of ``mods`` (raises InputError)."""
    if isinstance(value, Mapping):
        unknown = set(value) - set(mods)
        if unknown:
            raise InputError(f"{name} names unknown modalities {sorted(map(str, unknown))}; the data has {list(mods)}")


def per_modality(name, value, mods, settings, key, check=None) -> dict:
    """One setting per modality: the caller's ``value`` (a number for all modalities or a dict per modality) where
    given, else ``settings[m][key]`` (``modalities.toml``), else :data:`MODALITY_DEFAULTS` (None for a key it does
    not list). Each value goes through ``check(label, value)``; by default it must be finite, positive and at most
    :data:`MAX_PARAMETER` (raises InputError)."""
    check_known_modalities(name, value, mods)
    if check is None:
        def check(label, v):
            return check_positive(label, v, maximum=MAX_PARAMETER)
    out = {}
    for m in mods:
        if isinstance(value, Mapping) and m in value:
            v = value[m]
        elif value is not None and not isinstance(value, Mapping):
            v = value
        else:
            v = (settings.get(m) or {}).get(key, MODALITY_DEFAULTS.get(key))
        out[m] = check(f"{name}[{m!r}]", v)
    return out


def check_random_state(random_state) -> np.random.Generator:
    """Turn ``random_state`` into a :class:`numpy.random.Generator`.

    Parameters
    ----------
    random_state : None, int or numpy.random.Generator
        ``None`` gives fresh entropy, an int seeds a new PCG64 generator, and a
        Generator is returned as is (so that successive calls advance it).
    """
    if random_state is None:
        return np.random.default_rng()
    if isinstance(random_state, np.random.Generator):
        return random_state
    if is_int(random_state):
        if int(random_state) < 0:
            raise InputError(f"random_state must be a non-negative integer, got {random_state}")
        return np.random.default_rng(int(random_state))
    raise InputError(
        f"random_state must be None, an int or a numpy.random.Generator, got {type(random_state).__name__}"
    )


def spawn_seed(rng: np.random.Generator) -> int:
    """Draw a 63-bit integer seed from ``rng`` (for child generators)."""
    return int(rng.integers(0, 2**63 - 1, dtype=np.int64))


#: The methods of the simulated protocol (:func:`mhdp.protocol.evaluate`), here so the CLI can list them cheaply.
EVAL_METHODS = ("greedy", "lazy", "random", "best", "worst", "average")
#: What counts as correct in the protocol (:func:`mhdp.protocol.reference_categories`).
REFERENCES = ("auto", "labels", "twins", "label-posterior")


# ---------------------------------------------------------------------------
# Actions: names mapped to the modalities they yield
# ---------------------------------------------------------------------------


def default_actions(modalities: Sequence[str]) -> dict:
    """One action per modality, named after it (the paper's setting)."""
    return {m: (m,) for m in modalities}


def normalize_actions(actions, modalities: Sequence[str], *, source=None, error=InputError) -> dict:
    """Check an action map ``name -> modalities`` against the known modalities.

    ``None`` or an empty mapping gives :func:`default_actions`. A single
    modality may be given as a string. Returns ``{str: tuple of str}``; raises
    ``error`` (with ``path=source`` for :class:`mhdp.errors.DataError`) for an
    action that yields nothing or an unknown modality.
    """
    if actions is None or (isinstance(actions, Mapping) and not actions):
        return default_actions(modalities)
    if not isinstance(actions, Mapping):
        raise error("actions must map action names to the modalities they yield")
    kw = {"path": source} if source is not None else {}
    out = {}
    for name, mods in actions.items():
        mods = (mods,) if isinstance(mods, str) else tuple(mods)
        if not mods:
            raise error(f"action {name!r} yields no modality", **kw)
        for m in mods:
            if m not in modalities:
                raise error(f"action {name!r} yields unknown modality {m!r}; the modalities are {list(modalities)}", **kw)
        if len(set(mods)) != len(mods):
            raise error(f"action {name!r} names a modality twice: {list(mods)}", **kw)
        out[str(name)] = tuple(str(m) for m in mods)
    return out


def remaining_actions(actions: Mapping[str, Sequence[str]], observed: Iterable[str]) -> list:
    """The actions, in their order, that yield at least one modality not in ``observed``."""
    seen = set(observed)
    return [a for a, mods in actions.items() if not set(mods) <= seen]


# ---------------------------------------------------------------------------
# Object ids
# ---------------------------------------------------------------------------


def object_id(j: int) -> str:
    """The default id of the object at 0-based index ``j``: ``object01``, ``object02``, ..."""
    return f"object{j + 1:02d}"


def default_object_ids(n: int) -> list:
    """:func:`object_id` for ``0 .. n-1``."""
    return [object_id(j) for j in range(n)]


# ---------------------------------------------------------------------------
# Text shown to users: ids and names that may come from files
# ---------------------------------------------------------------------------

import unicodedata as _unicodedata  # noqa: E402

#: Unicode categories refused in ids and names and escaped by :func:`printable`:
#: control characters (``Cc``: ESC starts terminal escape sequences), format
#: characters (``Cf``: bidirectional overrides, zero-width characters, BOM),
#: surrogates (``Cs``) and line/paragraph separators (``Zl``, ``Zp``).
UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})


def _escape_char(ch: str) -> str:
    o = ord(ch)
    if o < 0x100:
        return f"\\x{o:02x}"
    if o < 0x10000:
        return f"\\u{o:04x}"
    return f"\\U{o:08x}"


def unsafe_char(text: str):
    """The first character of ``text`` in :data:`UNSAFE_CATEGORIES`, or None."""
    for ch in text:
        if _unicodedata.category(ch) in UNSAFE_CATEGORIES:
            return ch
    return None


def printable(text) -> str:
    """``text`` (converted with ``str``) with every unsafe character escaped.

    Control, format and separator characters (see :data:`UNSAFE_CATEGORIES`)
    become ``\\xNN``, ``\\uNNNN`` or ``\\UNNNNNNNN``, so that an id or a file
    name can be written to a terminal without it running an escape sequence.
    Use it for display only: other characters, backslashes included, are kept.
    """
    s = text if isinstance(text, str) else str(text)
    if unsafe_char(s) is None:
        return s
    return "".join(_escape_char(c) if _unicodedata.category(c) in UNSAFE_CATEGORIES else c for c in s)


def check_name(what: str, text, *, error=InputError, **kw) -> str:
    """``text`` as an id or name: a non-empty ``str`` without unsafe characters.

    ``what`` (e.g. ``"object id"``) is named in the message; ``error`` is the
    exception class, called with ``**kw`` (e.g. ``path=``, ``row=``).
    """
    if is_int(text):
        text = str(int(text))
    if not isinstance(text, str):
        raise error(f"{what} must be a string, got {type(text).__name__}", **kw)
    if not text.strip():
        raise error(f"{what} is empty", **kw)
    ch = unsafe_char(text)
    if ch is not None:
        raise error(
            f"{what} '{printable(text)}' contains the control or format character U+{ord(ch):04X} "
            "(refused: such characters can hide text or run terminal escape sequences)",
            **kw,
        )
    return text


#: The longest modality name accepted, in UTF-8 bytes (``<name>.csv`` must fit a file name of 255 bytes).
MAX_NAME_BYTES = 200

import re as _re  # noqa: E402

#: Names a dataset or raw folder ignores (hidden, README*, LICENSE*, COPYING*): no modality can be read back
#: from such a file, so none is named so (the same pattern as the folder readers').
_IGNORED_NAME = _re.compile(r"(?:\.|(?:readme|license|licence|copying)(?:\.|$))", _re.IGNORECASE)
#: Names a folder keeps for itself: its side file ``labels.csv``, and the ``[actions]`` table and ``layout`` line of
#: its ``modalities.toml``: a modality of that name could not be told from them.
_RESERVED_MODALITIES = ("labels", "actions", "layout")


def check_modality_name(text, *, error=InputError, **kw) -> str:
    """``text`` as a modality name: what a folder can hold as ``<name>.csv`` and read back.

    The one check of every modality name read from a file (a dataset or raw folder's file names, an encoder
    file, ``modalities.toml``, a model file): :func:`check_name` (a non-empty string without control or format
    characters), and no path separator (``/``, ``\\``), no leading ``.`` (``.`` and ``..`` included: hidden
    files are ignored), not a name the folders ignore (``README*``, ``LICENSE*``, ``COPYING*``) or a side file's
    (``labels``) or ``modalities.toml``'s own keys (``actions``, ``layout``), no leading or trailing space, at most :data:`MAX_NAME_BYTES` bytes of UTF-8. So a name from a
    crafted file can never make a writer leave its folder.
    """
    text = check_name("modality name", text, error=error, **kw)
    shown = printable(text if len(text) <= 60 else text[:60] + "...")
    why = None
    if "/" in text or "\\" in text:
        why = "holds a path separator ('/' or '\\')"
    elif text.startswith("."):
        why = "starts with '.' (hidden files are ignored, '..' leaves a folder)"
    elif text != text.strip():
        why = "starts or ends with a space"
    elif _IGNORED_NAME.match(text) or text.lower() in _RESERVED_MODALITIES:
        why = ("is a name a folder keeps for other files and settings (README*, LICENSE*, COPYING*, labels, actions, "
               "layout)")
    elif len(text.encode("utf-8")) > MAX_NAME_BYTES:
        why = f"is longer than {MAX_NAME_BYTES} bytes"
    if why is not None:
        raise error(f"modality name '{shown}' {why}: a modality is a file <name>.csv of its folder", **kw)
    return text
