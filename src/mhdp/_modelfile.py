"""Model files: reading them defensively and checking every value before it reaches a compiled kernel.

A model file (:meth:`mhdp.model.MHDP.save`) is a numpy ``.npz`` archive of plain
numeric arrays and one JSON string of metadata, read with ``allow_pickle=False``.
It is input from someone else: only the known members are read, every member's
size, their sum and the memory loading them takes (:mod:`mhdp._resources`) are
checked before anything is decompressed, every size and name the metadata
gives is bounded, and the metadata, the arrays' shapes and their values are
checked against each other. There is one format, written
in full: every metadata key is present (``null`` where a value does not apply).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from . import _resources
from ._validation import MAX_PARAMETER, check_int, check_name, printable, check_positive, check_real, is_int, normalize_actions, per_modality
from .errors import InputError, ModelFileError
from .representation import MAX_TOTAL as MAX_REPRESENTATION_TOTAL, Representation, resolve_representation

__all__ = ["FORMAT", "FORMAT_VERSION", "MAX_MEMBER_BYTES", "MAX_TOTAL_BYTES", "read", "check_archive_sizes", "check_meta", "check_sizes", "check_shapes", "check_values"]

#: The ``format`` key of the metadata.
FORMAT = "mhdp-model"
#: The version of the format written and read.
FORMAT_VERSION = 1
#: The balance rules a fitted representation may record.
_RULES = ("dispersion", "worth-median")
#: Largest total or feature count a representation may record (the largest a fit accepts).
_MAX_TOTAL = MAX_REPRESENTATION_TOTAL
#: Largest seed recorded (numpy seeds are any int; a file's are 128 bits at most).
MAX_SEED = 2**128 - 1
#: Largest number of sweeps a file's parameters may ask a refit for.
MAX_ITER = 10**7


def read(path, param_names: dict) -> tuple:
    """``(metadata, arrays)`` of the model file at ``path``, checked; raises :class:`ModelFileError`.

    ``param_names``: the estimator's constructor parameters (name -> default), which ``params`` must list.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")

    def refuse(msg):
        raise ModelFileError(f"{path}: invalid mhdp model file: {msg}")

    def shapes_checked(meta, shapes):
        meta = check_meta(meta, refuse, param_names)
        check_shapes(meta, shapes, refuse)
        return meta

    meta, arrays = _read_archive(path, shapes_checked)
    check_values(meta, arrays, refuse)
    return meta, arrays


#: Largest member of a model file read (uncompressed), whatever the metadata says.
MAX_MEMBER_BYTES = 2**30
#: Most members a model file may hold (its central directory is read only when it declares no more).
MAX_MEMBERS = 4096
#: Largest sum of the members' uncompressed sizes, whatever the metadata says.
MAX_TOTAL_BYTES = 2**32
_MAX_META_BYTES = 2**26
#: Memory parsing the metadata takes, per byte of its member (the JSON's Python objects), at most.
_META_PARSE_FACTOR = 8
#: Bytes read from a member at a time.
_CHUNK = 2**24
_META_KEYS = {"format", "format_version", "mhdp_version", "params", "seed", "modalities", "dims", "weights",
              "alpha0", "representation", "temper", "lam", "gamma", "n_tables", "object_ids", "actions", "chains"}
_ARRAY_KINDS = {  # member -> accepted dtype kinds, dtype it is converted to
    "category_counts": ("iuf", np.float64),
    "category_tables": ("iu", np.int64),
    "category_posterior": ("f", np.float64),
    "log_joint": ("f", np.float64),
    "lam_trace": ("f", np.float64),
    "gamma_trace": ("f", np.float64),
}
TRAINING = "training_counts/"
LABELS = "training_labels"  # optional: the training objects' labels (-1 = none)


def _npy_header(f):
    """(shape, fortran_order, dtype) of an .npy stream, refusing object dtypes."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise ValueError(f"dtype {dtype} is not a plain number or string")
    return shape, fortran, dtype


def _read_archive(path, check_shapes):
    """The metadata and the known arrays of a model file, read defensively.

    Every member must be a known ``.npy``; its declared uncompressed size must
    be at most :data:`MAX_MEMBER_BYTES` and equal its header plus its data.
    ``check_shapes(meta, shapes)`` gets the parsed metadata and
    ``{member: (shape, dtype)}`` of the arrays before any array is
    decompressed (only the headers are), and returns the checked metadata.
    """
    def bad(msg):
        raise ModelFileError(f"{path}: not an mhdp model file ({msg})")

    check_archive_sizes(path, bad)
    try:
        zf = zipfile.ZipFile(path)
    except Exception as exc:  # zipfile.BadZipFile, OSError, ValueError, ... from a damaged archive
        bad(f"not a readable .npz archive: {exc}")
    with zf:
        infos = zf.infolist()
        if len({i.filename for i in infos}) != len(infos):
            bad("an archive member appears twice")
        members = {}
        for info in infos:
            key = info.filename[:-4] if info.filename.endswith(".npy") else None
            if key is None or not (key == "meta" or key in _ARRAY_KINDS or key == LABELS
                                   or (key.startswith(TRAINING) and len(key) > len(TRAINING))):
                bad(f"unknown member {info.filename!r}")
            cap = _MAX_META_BYTES if key == "meta" else MAX_MEMBER_BYTES
            if info.file_size > cap:
                bad(f"member {key!r} declares {info.file_size} bytes, more than the {cap} allowed")
            members[key] = info
        if "meta" not in members:
            bad("no metadata")
        try:
            headers = {key: _member_header(zf, info, key, bad) for key, info in members.items()}
            _check_load_memory(members, headers, bad)
            meta = _parse_meta(_member_data(zf, members["meta"], headers["meta"], "meta", bad), bad)
            meta = check_shapes(meta, {k: (h[0], h[2]) for k, h in headers.items() if k != "meta"})
            arrays = {k: _member_data(zf, members[k], h, k, bad) for k, h in headers.items() if k != "meta"}
        except ModelFileError:
            raise
        except Exception as exc:  # anything a damaged archive raises: zipfile, zlib, numpy's header parser
            bad(f"{type(exc).__name__}: {exc}")
    return meta, arrays


def check_archive_sizes(path, bad, member_cap: int = None) -> None:
    """The sizes an ``.npz`` archive declares, checked before anything is decompressed (``bad(message)`` raises):
    at most :data:`MAX_MEMBERS` members (read from the end record, before the directory is parsed), each at most
    ``member_cap`` (default :data:`MAX_MEMBER_BYTES`) and all of them at most :data:`MAX_TOTAL_BYTES`."""
    cap = MAX_MEMBER_BYTES if member_cap is None else member_cap
    n = _declared_members(path)
    if n is not None and n > MAX_MEMBERS:
        bad(f"its archive declares {n} members, more than the {MAX_MEMBERS} allowed")
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
    except Exception as exc:  # zipfile.BadZipFile, OSError, ValueError, ... from a damaged archive
        bad(f"not a readable .npz archive: {exc}")
    big = next((i for i in infos if i.file_size > cap), None)
    if big is not None:
        bad(f"member {big.filename!r} declares {big.file_size} bytes, more than the {cap} allowed")
    total = sum(i.file_size for i in infos)
    if total > MAX_TOTAL_BYTES:
        bad(f"its members declare {total} bytes in all, more than the {MAX_TOTAL_BYTES} allowed")


def _declared_members(path):
    """The number of members the zip's end record declares (before the central directory is parsed), or None."""
    end_record = getattr(zipfile, "_EndRecData", None)
    if end_record is None:
        return None
    try:
        with open(path, "rb") as f:
            rec = end_record(f)
    except Exception:  # a damaged archive: zipfile.ZipFile says what is wrong
        return None
    return None if rec is None else int(rec[zipfile._ECD_ENTRIES_TOTAL])


def _member_header(zf, info, key, bad):
    """(shape, fortran_order, dtype, header length) of a member, its size checked against its header."""
    with zf.open(info) as f:
        shape, fortran, dtype = _npy_header(f)
        nbytes = (int(np.prod(shape, dtype=np.float64)) if shape else 1) * dtype.itemsize
        if f.tell() + nbytes != info.file_size:
            bad(f"member {key!r}: its header describes {nbytes} bytes of data, the archive {info.file_size - f.tell()}")
        return shape, fortran, dtype, f.tell()


def check_sizes(meta_text: str, arrays: dict, fail) -> None:
    """What :meth:`mhdp.model.MHDP.save` is about to write, against the caps :func:`read` applies (so that a saved
    file loads): the number of members, each one's size and their sum (``fail(message)`` raises)."""
    sizes = {"meta": 4 * len(meta_text) + 128}
    sizes.update({k: a.nbytes + 128 for k, a in arrays.items()})
    if len(sizes) > MAX_MEMBERS:
        fail(f"it would hold {len(sizes)} arrays, more than the {MAX_MEMBERS} a model file may hold (fewer modalities)")
    for key, n in sizes.items():
        cap = _MAX_META_BYTES if key == "meta" else MAX_MEMBER_BYTES
        if n > cap:
            fail(f"{key} would take {n} bytes, more than the {cap} a model file may hold in one member")
    if sum(sizes.values()) > MAX_TOTAL_BYTES:
        fail(f"its arrays would take {sum(sizes.values())} bytes, more than the {MAX_TOTAL_BYTES} a model file may hold")


def _load_bytes(members, headers) -> int:
    """Memory loading the members takes at most: each member's data, read once into its array; a copy where
    it is converted (another dtype or Fortran order); the metadata's Python objects; and the model's
    emission matrices (four (C+1, D) float arrays, :meth:`mhdp.model.MHDP._finish`)."""
    need = 0
    for key, info in members.items():
        shape, fortran, dtype, offset = headers[key]
        n = int(np.prod(shape, dtype=np.float64)) if shape else 1
        need += info.file_size - offset
        if key == "meta":
            need += _META_PARSE_FACTOR * info.file_size
        elif fortran or dtype.itemsize != 8 or not dtype.isnative or key == "category_tables":
            need += 8 * n
    shape = headers.get("category_counts", ((0, 0),))[0]
    if len(shape) == 2:
        need += 4 * 8 * (int(shape[0]) + 1) * int(shape[1])
    return need


def _check_load_memory(members, headers, bad):
    need = _load_bytes(members, headers)
    if need > _resources.memory_budget():
        bad(f"loading it would take about {_resources.gib(need)} of memory, more than {_resources.describe_budget()}")


def _member_data(zf, info, header, key, bad):
    """A member's array, read in chunks into a buffer of its declared size (one copy of the data, writable)."""
    shape, fortran, dtype, offset = header
    size = info.file_size - offset
    buf = np.empty(size, dtype=np.uint8)
    view = memoryview(buf)
    got = 0
    with zf.open(info) as f:
        f.read(offset)
        while got < size:
            chunk = f.read(min(_CHUNK, size - got))
            if not chunk:
                break
            view[got : got + len(chunk)] = chunk
            got += len(chunk)
    if got != size:
        bad(f"member {key!r} is truncated")
    return buf.view(dtype).reshape(shape, order="F" if fortran else "C")


def _parse_meta(arr, bad):
    if arr.dtype.kind != "U" or arr.shape != ():
        bad("the metadata is not a JSON string")

    def no_constants(name):
        raise ValueError(f"{name} is not a number in JSON")

    try:
        meta = json.loads(str(arr[()]), parse_constant=no_constants)
    except ValueError as exc:
        bad(f"the metadata is not valid JSON: {exc}")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        bad(f"the metadata does not say format {FORMAT!r}")
    return meta


def check_meta(meta, fail, param_names: dict) -> dict:
    """The metadata of a model file, checked (``fail(message)`` raises) and cleaned."""
    ver = meta.get("format_version")
    if not is_int(ver) or ver != FORMAT_VERSION:
        fail(f"format version {ver!r} is not supported (this mhdp reads version {FORMAT_VERSION})")
    unknown = set(meta) - _META_KEYS
    if unknown:
        fail(f"unknown metadata keys {sorted(unknown)}")
    missing = _META_KEYS - set(meta)
    if missing:
        fail(f"metadata keys {sorted(missing)} are missing")
    out = dict(meta)
    mods = meta["modalities"]
    if (not isinstance(mods, list) or not mods or not all(isinstance(m, str) and m for m in mods)
            or len(set(mods)) != len(mods)):
        fail("'modalities' must be a non-empty list of distinct names")
    out["modalities"] = mods = tuple(mods)
    try:
        for m in mods:
            _check_modality_name(m)
        out.update(_check_meta_values(meta, mods, param_names))
    except InputError as exc:
        fail(str(exc))
    return out


def check_shapes(meta, shapes, fail) -> None:
    """The arrays' names, dtypes and shapes (``shapes``: member -> (shape, dtype)) against the checked metadata."""
    mods, dims = meta["modalities"], meta["dims"]
    expected = set(_ARRAY_KINDS) | {TRAINING + m for m in mods} | ({LABELS} & set(shapes))
    if set(shapes) != expected:
        extra, lack = sorted(set(shapes) - expected), sorted(expected - set(shapes))
        fail(" ".join(([f"arrays {lack} are missing."] if lack else []) + ([f"unexpected arrays {extra}."] if extra else [])))
    for key, (shape, dtype) in shapes.items():
        if dtype.kind not in _ARRAY_KINDS.get(key, ("iu",))[0] or dtype.itemsize > 8:
            fail(f"array {key!r} has dtype {dtype}")
    D = sum(dims[m] for m in mods)
    J = len(meta["object_ids"])
    tables = shapes["category_tables"][0]
    if len(tables) != 1 or tables[0] < 1:
        fail(f"category_tables has shape {tables}, expected (C,) with at least one category")
    C = tables[0]
    want = {"category_counts": ((C, D), "categories x bins of all modalities"),
            "category_posterior": ((J, C), "objects x categories")}
    want.update({TRAINING + m: ((J, dims[m]), "objects x bins") for m in mods})
    if LABELS in shapes:
        want[LABELS] = ((J,), "one label per training object")
    for key, (shape, what) in want.items():
        if tuple(shapes[key][0]) != shape:
            fail(f"{key} has shape {tuple(shapes[key][0])}, expected {shape} ({what})")
    n = tuple(shapes["log_joint"][0])
    if len(n) != 1 or n[0] < 1:
        fail(f"the log-joint trace has shape {n}, expected (n_iter,) with n_iter >= 1")
    for key in ("lam_trace", "gamma_trace"):
        if tuple(shapes[key][0]) != n:
            fail(f"{key} has shape {tuple(shapes[key][0])}, expected {n} like the log-joint trace")


def check_values(meta, arrays, fail) -> None:
    """The arrays' values (shapes already checked); converts ``arrays`` in place to float64 / int64."""
    for key, a in arrays.items():
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            fail(f"array {key!r} holds NaN or infinite values")
        low = -1 if key == LABELS else 0
        if a.dtype.kind in "iu" and a.size and (a.min() < low or a.max() > 2**62):
            fail(f"array {key!r} holds negative or too large {'labels' if key == LABELS else 'counts'}")
        arrays[key] = np.asarray(a, dtype=_ARRAY_KINDS.get(key, ("iu", np.int64))[1], order="C")
    tables = arrays["category_tables"]
    if tables.min() < 1:
        fail("every category must have at least one table (category_tables >= 1)")
    if int(tables.sum()) != meta["n_tables"]:
        fail(f"category_tables sum to {int(tables.sum())}, the metadata says {meta['n_tables']} tables")
    counts = arrays["category_counts"]
    if counts.min() < -1e-9 * max(1.0, float(np.abs(counts).max())):
        fail("category_counts holds negative counts")
    post = arrays["category_posterior"]
    if post.min() < -1e-9 or not np.allclose(post.sum(axis=1), 1.0, rtol=0, atol=1e-6):
        fail("category_posterior rows must be probabilities summing to 1")
    for key in ("lam_trace", "gamma_trace"):
        if arrays[key].min() <= 0:
            fail(f"{key} holds non-positive values")
    if meta["chains"]["n_chains"] == 1 and meta["chains"]["log_joint"] != [float(arrays["log_joint"][-1])]:
        fail("chains log_joint of a single chain must be the last value of the log-joint trace")


def _check_modality_name(m) -> None:
    """A modality name as a data folder could hold it (``<name>.csv``): a name without unsafe characters that is
    a plain file name (no path separator, not ``.`` or ``..``); raises InputError."""
    check_name("modality name", m)
    if "/" in m or "\\" in m or m.strip() in (".", ".."):
        raise InputError(f"modality name {m!r} is not a plain file name (it holds a path separator or is . or ..)")


def _per_mod(meta, key, mods) -> dict:
    v = meta[key]
    if not isinstance(v, dict) or set(v) != set(mods):
        raise InputError(f"{key!r} must give a value (or null) for each modality {list(mods)}")
    return v


def _check_representation(rep, dims) -> dict:
    mods = list(dims)
    keys = {"resample", "balance", "variables", "features", "rule"}
    if not isinstance(rep, dict) or set(rep) != keys:
        raise InputError(f"'representation' must be an object with the keys {sorted(keys)}")
    out = {}
    for key, low in (("resample", 1), ("balance", 1), ("features", 0), ("variables", 2)):
        v = _per_mod(rep, key, mods)
        out[key] = {m: (None if x is None else check_int(f"representation {key}[{m!r}]", x, minimum=low,
                                                          maximum=dims[m] if key == "variables" else _MAX_TOTAL))
                    for m, x in v.items()}
    for m, x in out["variables"].items():
        if x is not None and dims[m] % x:
            raise InputError(f"representation variables[{m!r}] = {x} does not divide the modality's {dims[m]} bins")
        if x is not None and (out["resample"][m] is not None or out["balance"][m] is not None):
            raise InputError(f"modality {m!r} has {x} variables and cannot be resampled or balanced")
    rule = rep["rule"]
    if not (rule is None or (isinstance(rule, str) and rule in _RULES)):
        raise InputError(f"representation rule must be one of {', '.join(map(repr, _RULES))} or null, got {rule!r}")
    out["rule"] = rule
    return out


def _check_meta_values(meta, mods, param_names) -> dict:
    """The metadata's values, checked (raises InputError); ``mods`` already checked."""
    out = {}
    dims = meta["dims"]
    if not isinstance(dims, dict) or set(dims) != set(mods):
        raise InputError(f"'dims' must give the bins of each modality {list(mods)}")
    out["dims"] = {m: check_int(f"dims[{m!r}]", dims[m], minimum=1, maximum=2**31 - 1) for m in mods}
    for key, setting in (("weights", "weight"), ("alpha0", "alpha0")):
        out[key] = per_modality(key, _per_mod(meta, key, mods), mods, {}, setting)
    out["representation"] = _check_representation(meta["representation"], out["dims"])
    out["temper"] = {m: check_real(f"temper[{m!r}]", x, minimum=1e-6, maximum=1.0)
                     for m, x in _per_mod(meta, "temper", mods).items()}
    out["lam"] = check_positive("lam", meta["lam"], maximum=MAX_PARAMETER)
    out["gamma"] = check_positive("gamma", meta["gamma"], maximum=MAX_PARAMETER)
    out["n_tables"] = check_int("n_tables", meta["n_tables"], minimum=1, maximum=2**62)
    ids = meta["object_ids"]
    if not isinstance(ids, list) or not ids or not all(isinstance(i, str) for i in ids):
        raise InputError("'object_ids' must be a non-empty list of strings")
    seen = {}
    for j, i in enumerate(ids):
        check_name("object id", i)
        if i in seen:
            raise InputError(f"'object_ids' must be distinct: {printable(i)!r} is object {seen[i]} and object {j}")
        seen[i] = j
    out["seed"] = check_int("seed", meta["seed"], minimum=0, maximum=MAX_SEED)
    actions = meta["actions"]
    if actions is not None:
        if not isinstance(actions, dict) or not actions or not all(
                isinstance(v, list) and all(isinstance(x, str) for x in v) for v in actions.values()):
            raise InputError("'actions' must map action names to lists of modalities")
        for a in actions:
            check_name("action name", a)
        actions = {a: list(v) for a, v in normalize_actions(actions, mods).items()}
    out["actions"] = actions
    out["chains"] = _check_chains(meta["chains"])
    out["params"] = _check_params(meta["params"], mods, param_names)
    return out


def _check_chains(ch) -> dict:
    """The ``chains`` report of a model file (raises InputError)."""
    keys = {"n_chains", "best", "ari", "log_joint", "score"}
    if not isinstance(ch, dict) or set(ch) != keys:
        raise InputError(f"'chains' must be an object with the keys {sorted(keys)}")
    n = check_int("chains n_chains", ch["n_chains"], minimum=1, maximum=10**6)
    best = check_int("chains best", ch["best"], minimum=0, maximum=n - 1)
    if n == 1:
        if ch["ari"] is not None:
            raise InputError("chains ari must be null for a single chain")
        ari = None
    else:
        ari = check_real("chains ari", ch["ari"], minimum=-1.0, maximum=1.0)
    out = {"n_chains": n, "best": best, "ari": ari}
    for key in ("log_joint", "score"):
        v = ch[key]
        if not isinstance(v, list) or len(v) != n:
            raise InputError(f"chains {key} must be a list of {n} numbers")
        out[key] = [check_real(f"chains {key}", x) for x in v]
    if max(out["score"]) != out["score"][best]:
        raise InputError("chains best is not the chain with the highest score")
    return out


def _check_params(params, mods, param_names: dict) -> dict:
    """The constructor parameters stored in a model file, every one present (raises InputError)."""
    if not isinstance(params, dict):
        raise InputError("'params' must be a JSON object")
    if set(params) != set(param_names):
        unknown, lack = sorted(set(params) - set(param_names)), sorted(set(param_names) - set(params))
        raise InputError(" ".join(([f"unknown parameters {unknown}."] if unknown else [])
                                  + ([f"parameters {lack} are missing."] if lack else [])))
    p = dict(params)
    check_int("params n_iter", p["n_iter"], minimum=1, maximum=MAX_ITER)
    check_positive("params lam", p["lam"], maximum=MAX_PARAMETER)
    check_positive("params gamma", p["gamma"], maximum=MAX_PARAMETER)
    check_int("params split_merge", p["split_merge"], minimum=0, maximum=10**6)
    r = p["representation"]  # a preset's name stays a name (as the caller gave it), an object becomes a Representation
    p["representation"] = resolve_representation(r) and r if isinstance(r, str) else Representation.from_json(r)
    if not isinstance(r, str):
        _check_representation_params(p["representation"], mods)
    for key, setting in (("alpha0", "alpha0"), ("weights", "weight")):
        v = p[key]
        if v is not None:
            if isinstance(v, (list, str, bool)):
                raise InputError(f"params {key} must be a number or a per-modality object, got {v!r}")
            per_modality(f"params {key}", v, mods, {}, setting)
    if not isinstance(p["resample_hyper"], bool):
        raise InputError(f"params resample_hyper must be true or false, got {p['resample_hyper']!r}")
    hp = p["hyper_prior"]
    if not isinstance(hp, (list, tuple)) or len(hp) != 2:
        raise InputError(f"params hyper_prior must be a pair, got {hp!r}")
    p["hyper_prior"] = tuple(check_positive("params hyper_prior", x, maximum=MAX_PARAMETER) for x in hp)
    if p["random_state"] is not None:
        check_int("params random_state", p["random_state"], minimum=0, maximum=MAX_SEED)
    return p


def _check_representation_params(rep, mods) -> None:
    """The sizes a stored ``Representation`` parameter asks a refit for, bounded (raises InputError)."""
    for key, low, high in (("resample", 1, MAX_REPRESENTATION_TOTAL), ("balance", 1, MAX_REPRESENTATION_TOTAL),
                           ("variables", 1, 2**31 - 1)):
        v = getattr(rep, key)
        if isinstance(v, dict):
            unknown = sorted(set(map(str, v)) - set(mods))
            if unknown:
                raise InputError(f"params representation {key} names unknown modalities {unknown}")
            for m, x in v.items():
                if x is not None and not (key == "variables" and x == "auto"):
                    check_int(f"params representation {key}[{m!r}]", x, minimum=low, maximum=high)
        elif is_int(v):
            check_int(f"params representation {key}", v, minimum=low, maximum=high)
