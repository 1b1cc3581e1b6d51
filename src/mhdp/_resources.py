"""The memory this process may use: the one budget every memory check compares its estimate with.

:func:`memory_budget` is half of the smallest of the machine's physical
memory and the limits the process runs under that are set: ``ulimit -v``
(``RLIMIT_AS``, less the address space already mapped), ``RLIMIT_DATA``
(less the data already mapped) and the memory limit of its control group
(cgroup v2 ``memory.max``, v1 ``memory.limit_in_bytes``, of its own group
and the groups above it, less what the group already uses, page cache aside).
Half, because the estimates of the checks are rough and the process needs
room for what they leave out. A size refused against it is refused before
anything is allocated, with one message naming the budget
(:func:`describe_budget`).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["memory_budget", "memory_limit", "describe_budget", "gib"]

#: Budget when nothing can be read (no physical memory size, no limit).
DEFAULT_BUDGET = 8 * 2**30
#: Estimates below this are never refused (no check reads the limits for them: reading them takes ~0.2 ms).
SMALL = 2**26
#: Values at or above this are "no limit" (cgroup v1 writes 2^63 rounded down to a page).
_UNLIMITED = 2**60


def gib(nbytes) -> str:
    """``nbytes`` in GiB, three significant digits."""
    return f"{nbytes / 2**30:.3g} GiB"


def _physical() -> int | None:
    try:
        n = int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None
    return n if n > 0 else None


def _status_bytes(field: str) -> int | None:
    """A ``kB`` field of ``/proc/self/status`` (``VmSize``, ``VmData``) in bytes, or None."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _rlimits() -> list:
    """``(room, limit, what)`` for RLIMIT_AS and RLIMIT_DATA where set."""
    try:
        import resource
    except ImportError:  # not on this platform
        return []
    out = []
    for name, field, what in (("RLIMIT_AS", "VmSize", "address-space limit (ulimit -v)"),
                              ("RLIMIT_DATA", "VmData", "data-segment limit (ulimit -d)")):
        res = getattr(resource, name, None)
        if res is None:
            continue
        try:
            soft, _hard = resource.getrlimit(res)
        except (OSError, ValueError):
            continue
        if soft == resource.RLIM_INFINITY or soft < 0 or soft >= _UNLIMITED:
            continue
        used = _status_bytes(field) or 0
        out.append((max(int(soft) - used, 0), int(soft), what))
    return out


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    if text == "max":
        return None
    try:
        v = int(text)
    except ValueError:
        return None
    return v if 0 < v < _UNLIMITED else None


def _stat_field(path: Path, field: str) -> int:
    try:
        for line in path.read_text().splitlines():
            k, _, v = line.partition(" ")
            if k == field:
                return int(v)
    except (OSError, ValueError):
        pass
    return 0


def _cgroup_dirs(proc_cgroup="/proc/self/cgroup", root="/sys/fs/cgroup") -> list:
    """``(version, directory)`` of this process's memory cgroup and its ancestors, own group first."""
    try:
        lines = Path(proc_cgroup).read_text().splitlines()
    except OSError:
        return []
    root = Path(root)
    out = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        hid, controllers, rel = parts
        if hid == "0" and controllers == "":
            version, base = 2, root if (root / "cgroup.controllers").exists() else root / "unified"
        elif "memory" in controllers.split(","):
            version, base = 1, root / "memory"
        else:
            continue
        rel = rel.strip().lstrip("/")
        d = base / rel if rel else base
        # inside a cgroup namespace the own group is the mount's root: the path may not exist below it
        chain = []
        while True:
            chain.append(d)
            if d == base or base not in d.parents:
                break
            d = d.parent
        if base not in chain:
            chain.append(base)
        out.extend((version, c) for c in chain if c.is_dir())
    return out


def _cgroup_limits() -> list:
    """``(room, limit, what)`` for each memory cgroup limit set on this process's group or above it."""
    out = []
    for version, d in _cgroup_dirs():
        if version == 2:
            limit = _read_int(d / "memory.max")
            used = _read_int(d / "memory.current")
            cache = _stat_field(d / "memory.stat", "inactive_file")
            what = "cgroup memory.max"
        else:
            limit = _read_int(d / "memory.limit_in_bytes")
            used = _read_int(d / "memory.usage_in_bytes")
            cache = _stat_field(d / "memory.stat", "total_inactive_file")
            what = "cgroup memory.limit_in_bytes"
        if limit is not None:
            out.append((max(limit - max((used or 0) - cache, 0), 0), limit, what))
    return out


def memory_limit():
    """``(room, limit, what)`` of the tightest limit set on this process (the least room left), or None.

    ``room`` is what the limit leaves: the limit less the address space
    (``RLIMIT_AS``), the data (``RLIMIT_DATA``) or the group's memory use
    (cgroups) already taken.
    """
    limits = _rlimits() + _cgroup_limits()
    return min(limits) if limits else None


def _budget_and_source() -> tuple:
    phys = _physical()
    lim = memory_limit()
    if lim is not None and (phys is None or lim[0] < phys):
        room, limit, what = lim
        return room // 2, f"half of the {gib(room)} left under the {gib(limit)} {what}"
    if phys is not None:
        return phys // 2, "half of the physical memory"
    return DEFAULT_BUDGET, "the default: the physical memory is unknown"


def memory_budget() -> int:
    """Bytes a fit, a recognition, an information gain or a model file may use (see the module's docstring)."""
    return _budget_and_source()[0]


def describe_budget() -> str:
    """``'the 3.2 GiB allowed (half of ...)'``: the budget and where it comes from, for a message."""
    budget = memory_budget()
    real, src = _budget_and_source()
    return f"the {gib(budget)} allowed ({src if budget == real else 'the budget set for this process'})"
