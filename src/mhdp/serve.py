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

Limits (each answered with ``"ok": false`` and the server goes on): a line is
read in chunks and may hold at most ``max_line`` characters (:data:`MAX_LINE`,
16 MiB; a longer one is skipped to its newline); an ``id`` is a string of at
most :data:`MAX_ID` characters or an integer within int64; counts are
non-negative integers whose sum fits int64; a seed is below 2^63; the stop
rule's ``confidence`` lies in [0, 1] and its ``budget`` is at most 10^6
(:func:`mhdp.session.check_stop`); a session's decisions may cost at most
``max_work`` Gibbs sweeps (:data:`mhdp.session.MAX_WORK`, 2 x 10^7, checked
before it starts: :func:`mhdp.session.check_work`), so that no request stalls
the other sessions; at most ``max_sessions`` (:data:`MAX_SESSIONS`) live at
once. A ``state`` is checked as strictly as a model file
(:meth:`mhdp.session.Session.from_json`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Mapping

import numpy as np

from ._validation import check_int, is_int, is_real
from .active import as_perceiver
from .decision import DECISION_MC
from .errors import InputError
from .labels import TARGETS
from .session import MAX_SEED, MAX_WORK, Session, _short, check_counts, check_stop, check_work, session_work

__all__ = ["serve", "handle", "SessionServer", "OPS", "START_OPTIONS", "MAX_LINE", "MAX_ID", "MAX_SESSIONS"]

#: The operations a request may name.
OPS = ("start", "suggest", "observe", "posterior", "save", "end")
#: Optional keys of a ``start`` request (``seed`` is the session's ``random_state``).
START_OPTIONS = ("method", "costs", "stop", "n_samples", "seed", "target")
#: Longest request line (characters, without its newline).
MAX_LINE = 16 * 2**20
#: Longest string id (characters).
MAX_ID = 256
#: Most sessions alive at once.
MAX_SESSIONS = 1024
_INT64 = 2**63
_SETTINGS = ("n_samples", "target")  # the start options that are recognition settings (RecognitionSettings)

_KEYS = {
    "start": {"op", "id", "observe", "state", *START_OPTIONS},
    "suggest": {"op", "id"},
    "observe": {"op", "id", "action", "counts"},
    "posterior": {"op", "id"},
    "save": {"op", "id"},
    "end": {"op", "id"},
}


#: Longest error message of an answer (characters): a message quoting a client's huge key or name is cut.
MAX_ERROR = 1000


def _cut(message: str) -> str:
    return message if len(message) <= MAX_ERROR else message[:MAX_ERROR] + f"... ({len(message):,} characters)"


def _check_id(rid):
    """The request's id: a string of at most MAX_ID characters, or an integer within int64."""
    if isinstance(rid, str):
        if len(rid) > MAX_ID:
            raise InputError(f"an \"id\" string has at most {MAX_ID} characters, got {len(rid)}")
        return rid
    if is_int(rid):
        if not -_INT64 <= rid < _INT64:
            raise InputError(f"an integer \"id\" must fit int64, got {_short(rid)}")
        return rid
    raise InputError("every request needs an \"id\": a string or an integer")


def _no_constant(name):
    raise InputError(f"not valid JSON: {name} is not a number in strict JSON")


def _num(x):
    """A finite float, or None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _start_option(key: str, value):
    """A ``start`` option checked for its JSON type (the session checks the rest)."""
    if key == "method":
        if value not in ("greedy", "lazy", "random"):
            raise InputError(f"start: method must be 'greedy', 'lazy' or 'random', got {_short(value)}")
        return value
    if key == "target":
        if value not in TARGETS:
            raise InputError(f"start: target must be one of {', '.join(map(repr, TARGETS))}, got {_short(value)}")
        return value
    if value is None:
        if key in ("method", "n_samples", "seed"):
            raise InputError(f"start: {key} cannot be null")
        return None
    if key == "stop":
        return check_stop(value, "start: stop")
    if key == "costs":
        if not isinstance(value, Mapping) or not all(is_real(c) for c in value.values()):
            raise InputError("start: costs must map action names to numbers")
        return {str(a): float(c) for a, c in value.items()}
    if key == "n_samples":
        return check_int("start: n_samples", value, minimum=2)
    return check_int("start: seed", value, minimum=0, maximum=MAX_SEED)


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
    max_work : int or None, default=MAX_WORK
        Most Gibbs sweeps one decision of a session may cost
        (:func:`mhdp.session.check_work`, checked at ``start`` and for a
        resumed ``state`` before anything runs), or the cost of a session on
        the server's own settings if that is more; None: no limit.
    max_sessions : int, default=MAX_SESSIONS
        Most sessions alive at once.
    **session_defaults
        Keyword arguments of :class:`mhdp.session.Session` used when a
        ``start`` request does not set them (a request's ``seed`` is its
        ``random_state``).
    """

    def __init__(self, perceiver, settings=None, *, max_work: int | None = MAX_WORK, max_sessions: int = MAX_SESSIONS,
                 **session_defaults):
        self.perceiver = as_perceiver(perceiver, settings=settings)
        self.session_defaults = dict(session_defaults)
        # the server's own sessions are the operator's choice: a request may ask for up to the larger of the two
        self.max_work = None if max_work is None else max(
            check_int("max_work", max_work, minimum=1),
            session_work(self.perceiver, self.session_defaults.get("mc", DECISION_MC)))
        self.max_sessions = check_int("max_sessions", max_sessions, minimum=1)
        self.sessions = {}

    # ------------------------------------------------------------ requests
    def handle(self, line: str) -> dict:
        """The answer (a dict, JSON-ready) to one request line."""
        rid, op = None, None
        try:
            try:
                req = json.loads(line, parse_constant=_no_constant)
            except (ValueError, RecursionError) as exc:  # JSONDecodeError, an integer of too many digits, too deep
                raise InputError(f"not valid JSON: {exc}") from None
            if not isinstance(req, dict):
                raise InputError("a request must be a JSON object")
            raw_id, bad_op = req.get("id"), req.get("op")
            op = bad_op if isinstance(bad_op, str) and len(bad_op) <= MAX_ID else None
            rid = _check_id(raw_id)
            if "op" not in req:
                raise InputError(f"the request has no \"op\": one of {', '.join(OPS)}")
            if op not in OPS:
                raise InputError(f"unknown op {_short(bad_op)}; the ops are {', '.join(OPS)}")
            extra = set(req) - _KEYS[op]
            if extra:
                raise InputError(f"{op}: unknown keys {_short(sorted(extra))}; allowed: {sorted(_KEYS[op])}")
            data = getattr(self, "_op_" + op)(rid, req)
            return {"ok": True, "id": rid, "op": op, **data}
        except InputError as exc:
            return {"ok": False, "id": rid, "op": op, "error": _cut(str(exc))}
        except Exception as exc:  # a bug must not take every other session down with it
            return {"ok": False, "id": rid, "op": op, "error": _cut(f"internal error: {type(exc).__name__}: {exc}")}

    def _get(self, rid):
        if rid not in self.sessions:
            raise InputError(f"unknown session id {rid!r}: start it first (or it has ended)")
        return self.sessions[rid]

    def _op_start(self, rid, req):
        if rid in self.sessions:
            raise InputError(f"session id {rid!r} is already in use: end it first or choose another id")
        if len(self.sessions) >= self.max_sessions:
            raise InputError(f"{len(self.sessions)} sessions are open, the most this server keeps: end one first")
        if "state" in req:
            if not isinstance(req["state"], str):
                raise InputError("start: \"state\" must be the string a \"save\" answer gave")
            others = set(req) - {"op", "id", "state"}
            if others:
                raise InputError(f"start: a resumed session takes its settings from its state; drop {sorted(others)}")
            try:
                s = Session.from_json(self.perceiver, req["state"], max_work=self.max_work)
            except InputError as exc:
                raise InputError(f"start: {exc}") from None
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
            observed = check_counts(req.get("observe", {}), "observe")
            ap = self.perceiver
            if changes:  # the same models and actions, other recognition settings
                ap = as_perceiver(ap.models, ap.actions, dataclasses.replace(ap.settings, **changes))
            check_work(ap, kw.get("mc", DECISION_MC), self.max_work, "start")  # before any recognition runs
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
            raise InputError(f"unknown action {_short(action)}; the actions are {list(s.actions)}")
        if "counts" not in req:
            raise InputError("observe needs \"counts\": {modality: [counts]} for the modalities the action yields")
        obs = check_counts(req["counts"], "counts")
        for m in obs:
            if m not in s.actions[action]:
                raise InputError(f"counts: action {action!r} yields {list(s.actions[action])}, not modality {_short(m)}")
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


def _lines(infile, max_line: int):
    """The lines of ``infile``, read in chunks of at most ``max_line + 1`` characters: a longer line is consumed to
    its newline without being kept and comes out as None."""
    while True:
        line = infile.readline(max_line + 1)
        if not line:
            return
        if len(line) > max_line and not (len(line) == max_line + 1 and line.endswith("\n")):
            while line and not line.endswith("\n"):  # skip to the next newline, one bounded chunk at a time
                line = infile.readline(max_line + 1)
            yield None
        else:
            yield line


def serve(perceiver, infile, outfile, settings=None, *, max_line: int = MAX_LINE, max_work: int | None = MAX_WORK,
          max_sessions: int = MAX_SESSIONS, **session_defaults) -> int:
    """Answer JSON-lines requests from ``infile`` on ``outfile`` until end of input.

    Parameters
    ----------
    perceiver : ActivePerception, MHDP or sequence of MHDP
        See :class:`SessionServer`.
    infile, outfile : text file objects
        E.g. ``sys.stdin`` and ``sys.stdout``, or :class:`io.StringIO`.
    settings : RecognitionSettings, optional
        The recognition settings (when ``perceiver`` is a model or models).
    max_line : int, default=MAX_LINE
        Longest request line (characters); a longer one is answered
        ``"ok": false`` and skipped to its newline, never held in memory.
    max_work, max_sessions
        See :class:`SessionServer`.
    **session_defaults
        Default keyword arguments of :class:`mhdp.session.Session`
        (``method``, ``mc``, ...).

    Returns
    -------
    int
        The number of requests answered.
    """
    max_line = check_int("max_line", max_line, minimum=1)
    server = SessionServer(perceiver, settings, max_work=max_work, max_sessions=max_sessions, **session_defaults)
    n = 0
    for line in _lines(infile, max_line):
        if line is None:
            answer = json.dumps({"ok": False, "id": None, "op": None,
                                 "error": f"the request line is longer than {max_line:,} characters: skipped"})
        elif not line.strip():
            continue
        else:
            answer = handle(server, line)
        outfile.write(answer + "\n")
        outfile.flush()
        n += 1
    return n
