"""A JSON-lines server for :class:`mhdp.session.Session`: the robot loop from any language.

One request per line on ``infile``, one answer per request on ``outfile``, in
order, each flushed at once. Many sessions live side by side, keyed by their
``id`` (a string or an integer, chosen by the client). Requests::

    {"op": "start", "id": "a", "observe": {"v": [3, 0, 5]}}    # optional keys: method, costs, stop
        # ({"gain", "confidence", "budget", "time_budget"}: mhdp.selection.StopRule), n_samples, seed, target;
        # or "state" (from "save") to resume
    {"op": "suggest", "id": "a"}
    {"op": "observe", "id": "a", "action": "ah", "counts": {"ah": [1, 2, 0]}}
    {"op": "posterior", "id": "a"}
    {"op": "save", "id": "a"}
    {"op": "end", "id": "a"}

Answers carry ``"ok": true``, the request's ``id`` and ``op`` and their data:

* ``start``, ``observe``, ``posterior``, ``end``: ``posterior`` (list, last
  entry = a not-yet-seen category), ``category``, ``history``, ``spent``,
  ``remaining`` (``start`` adds ``actions``: name -> modalities);
* ``suggest``: ``action`` (null when the session should stop), ``gain``,
  ``stderr``, ``gains`` ({action: {"value", "stderr"}}) and ``reason`` (null,
  or "stop_gain", "stop_confidence", "budget", "no_actions");
* ``save``: ``state`` (a string to pass back as ``start``'s ``"state"``).

A malformed line, an unknown op or id, or bad counts or options get
``{"ok": false, "id": <id or null>, "op": <op or null>, "error": "..."}``
and the server goes on. Output is strict JSON (no NaN: null where there is no
value). Blank lines are skipped.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Mapping

import numpy as np

from ._validation import check_int, check_real, is_int, is_real
from .active import as_perceiver
from .errors import InputError
from .labels import TARGETS
from .selection import StopRule
from .session import Session

__all__ = ["serve", "handle", "SessionServer", "OPS", "START_OPTIONS"]

#: The operations a request may name.
OPS = ("start", "suggest", "observe", "posterior", "save", "end")
#: Optional keys of a ``start`` request (``seed`` is the session's ``random_state``).
START_OPTIONS = ("method", "costs", "stop", "n_samples", "seed", "target")
_STOP_KEYS = ("gain", "confidence", "budget", "time_budget")  # the fields of mhdp.selection.StopRule
_SETTINGS = ("n_samples", "target")  # the start options that are recognition settings (RecognitionSettings)

_KEYS = {
    "start": {"op", "id", "observe", "state", *START_OPTIONS},
    "suggest": {"op", "id"},
    "observe": {"op", "id", "action", "counts"},
    "posterior": {"op", "id"},
    "save": {"op", "id"},
    "end": {"op", "id"},
}


def _no_constant(name):
    raise InputError(f"not valid JSON: {name} is not a number in strict JSON")


def _num(x):
    """A finite float, or None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _counts(obj, what: str) -> dict:
    """JSON counts ``{modality: [int, ...]}`` as numpy arrays (the session checks bins and modalities)."""
    if not isinstance(obj, Mapping):
        raise InputError(f"{what} must be an object mapping modality names to lists of counts")
    out = {}
    for m, v in obj.items():
        if not isinstance(v, list) or not all(is_int(c) for c in v):
            raise InputError(f"{what}: modality {m!r} must be a list of integer counts")
        if any(c < 0 for c in v):
            raise InputError(f"{what}: modality {m!r} has a negative count")
        out[m] = np.asarray(v, dtype=np.int64)
    return out


def _start_option(key: str, value):
    """A ``start`` option checked for its JSON type (the session checks the rest)."""
    if key == "method":
        if value not in ("greedy", "lazy", "random"):
            raise InputError(f"start: method must be 'greedy', 'lazy' or 'random', got {value!r}")
        return value
    if key == "target":
        if value not in TARGETS:
            raise InputError(f"start: target must be one of {', '.join(map(repr, TARGETS))}, got {value!r}")
        return value
    if value is None:
        if key in ("method", "n_samples", "seed"):
            raise InputError(f"start: {key} cannot be null")
        return None
    if key == "stop":
        if not isinstance(value, Mapping):
            raise InputError(f"start: stop must be an object with the keys {', '.join(_STOP_KEYS)}")
        extra = sorted(set(value) - set(_STOP_KEYS))
        if extra:
            raise InputError(f"start: stop: unknown keys {extra}; allowed: {list(_STOP_KEYS)}")
        rule = {}
        for k, v in value.items():
            if v is None:
                rule[k] = None
            elif k == "budget":
                rule[k] = check_int("start: stop.budget", v, minimum=0)
            else:
                rule[k] = check_real(f"start: stop.{k}", v)
        return StopRule(**rule)
    if key == "costs":
        if not isinstance(value, Mapping) or not all(is_real(c) for c in value.values()):
            raise InputError("start: costs must map action names to numbers")
        return {str(a): float(c) for a, c in value.items()}
    if key == "n_samples":
        return check_int("start: n_samples", value, minimum=2)
    if key == "seed":
        return check_int("start: seed", value, minimum=0)
    return check_real(f"start: {key}", value)


def _state(s) -> dict:
    out = {
        "posterior": [_num(p) for p in np.asarray(s.posterior, dtype=np.float64)],
        "category": int(s.category),
        "history": list(s.history),
        "spent": _num(s.spent),
        "remaining": list(s.remaining),
    }
    if s.perceiver.settings.target == "labels":
        out["label_posterior"] = {str(k): _num(v) for k, v in s.label_posterior.items()}
    return out


class SessionServer:
    """The sessions of one server, keyed by id; :meth:`handle` answers one request line.

    Parameters
    ----------
    perceiver : ActivePerception, MHDP or sequence of MHDP
        The perceiver every session shares, or a fitted model or an ensemble
        (several models fitted on the same data with different seeds: every
        session then ranks actions by the gain averaged over them, see
        :class:`mhdp.session.Session`) from which one is built with
        ``settings`` (:func:`mhdp.active.as_perceiver`). A ``start`` request
        naming ``n_samples`` or ``target`` gets a perceiver of the same models
        with those settings changed.
    settings : RecognitionSettings, optional
    **session_defaults
        Keyword arguments of :class:`mhdp.session.Session` used when a
        ``start`` request does not set them (a request's ``seed`` is its
        ``random_state``).
    """

    def __init__(self, perceiver, settings=None, **session_defaults):
        self.perceiver = as_perceiver(perceiver, settings=settings)
        self.session_defaults = dict(session_defaults)
        self.sessions = {}

    # ------------------------------------------------------------ requests
    def handle(self, line: str) -> dict:
        """The answer (a dict, JSON-ready) to one request line."""
        rid, op = None, None
        try:
            try:
                req = json.loads(line, parse_constant=_no_constant)
            except (json.JSONDecodeError, RecursionError) as exc:
                raise InputError(f"not valid JSON: {exc}") from None
            if not isinstance(req, dict):
                raise InputError("a request must be a JSON object")
            rid, bad_op = req.get("id"), req.get("op")
            op = bad_op if isinstance(bad_op, str) else None
            if not isinstance(rid, str) and not is_int(rid):
                rid = None
                raise InputError("every request needs an \"id\": a string or an integer")
            if op not in OPS:
                raise InputError(f"unknown op {bad_op!r}; the ops are {', '.join(OPS)}")
            extra = set(req) - _KEYS[op]
            if extra:
                raise InputError(f"{op}: unknown keys {sorted(extra)}; allowed: {sorted(_KEYS[op])}")
            data = getattr(self, "_op_" + op)(rid, req)
            return {"ok": True, "id": rid, "op": op, **data}
        except InputError as exc:
            return {"ok": False, "id": rid, "op": op, "error": str(exc)}
        except Exception as exc:  # a bug must not take every other session down with it
            return {"ok": False, "id": rid, "op": op, "error": f"internal error: {type(exc).__name__}: {exc}"}

    def _get(self, rid):
        if rid not in self.sessions:
            raise InputError(f"unknown session id {rid!r}: start it first (or it has ended)")
        return self.sessions[rid]

    def _op_start(self, rid, req):
        if rid in self.sessions:
            raise InputError(f"session id {rid!r} is already in use: end it first or choose another id")
        if "state" in req:
            if not isinstance(req["state"], str):
                raise InputError("start: \"state\" must be the string a \"save\" answer gave")
            others = set(req) - {"op", "id", "state"}
            if others:
                raise InputError(f"start: a resumed session takes its settings from its state; drop {sorted(others)}")
            try:
                s = Session.from_json(self.perceiver, req["state"])
            except (ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
                if isinstance(exc, InputError):
                    raise
                raise InputError(f"start: not a saved session state: {exc}") from None
        else:
            kw = dict(self.session_defaults)
            changes = {}
            for k in START_OPTIONS:
                if k in req:
                    value = _start_option(k, req[k])
                    if k in _SETTINGS:
                        changes[k] = value
                    else:
                        kw["random_state" if k == "seed" else k] = value
            observed = _counts(req.get("observe", {}), "observe")
            ap = self.perceiver
            if changes:  # the same models and actions, other recognition settings
                ap = as_perceiver(ap.models, ap.actions, dataclasses.replace(ap.settings, **changes))
            s = Session(ap, observed, **kw)
        self.sessions[rid] = s
        return {**_state(s), "actions": {a: list(m) for a, m in s.actions.items()}}

    def _op_suggest(self, rid, req):
        sug = self._get(rid).suggest()
        return {
            "action": sug.action,
            "gain": _num(sug.gain),
            "stderr": _num(sug.stderr),
            "gains": {a: {"value": _num(g.value), "stderr": _num(g.stderr)} for a, g in (sug.gains or {}).items()},
            "reason": sug.reason,
        }

    def _op_observe(self, rid, req):
        s = self._get(rid)
        action = req.get("action")
        if not isinstance(action, str):
            raise InputError("observe needs \"action\": the name of the action taken")
        if action not in s.actions:
            raise InputError(f"unknown action {action!r}; the actions are {list(s.actions)}")
        if "counts" not in req:
            raise InputError("observe needs \"counts\": {modality: [counts]} for the modalities the action yields")
        obs = _counts(req["counts"], "counts")
        for m in obs:
            if m not in s.actions[action]:
                raise InputError(f"counts: action {action!r} yields {list(s.actions[action])}, not modality {m!r}")
        s.observe(action, obs)
        return _state(s)

    def _op_posterior(self, rid, req):
        return _state(self._get(rid))

    def _op_save(self, rid, req):
        return {"state": self._get(rid).to_json()}

    def _op_end(self, rid, req):
        s = self._get(rid)
        del self.sessions[rid]
        return _state(s)


def handle(server: SessionServer, line: str) -> str:
    """One request line in, one strict-JSON answer line out (no newline)."""
    return json.dumps(server.handle(line), allow_nan=False)


def serve(perceiver, infile, outfile, settings=None, **session_defaults) -> int:
    """Answer JSON-lines requests from ``infile`` on ``outfile`` until end of input.

    Parameters
    ----------
    perceiver : ActivePerception, MHDP or sequence of MHDP
        See :class:`SessionServer`.
    infile, outfile : text file objects
        E.g. ``sys.stdin`` and ``sys.stdout``, or :class:`io.StringIO`.
    settings : RecognitionSettings, optional
        The recognition settings (when ``perceiver`` is a model or models).
    **session_defaults
        Default keyword arguments of :class:`mhdp.session.Session`
        (``method``, ``mc``, ...).

    Returns
    -------
    int
        The number of requests answered.
    """
    server = SessionServer(perceiver, settings, **session_defaults)
    n = 0
    for line in iter(infile.readline, ""):
        if not line.strip():
            continue
        outfile.write(handle(server, line) + "\n")
        outfile.flush()
        n += 1
    return n
