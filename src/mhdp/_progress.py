"""Progress of long work, for a terminal and for logs.

:func:`tqdm` takes tqdm's keywords. On a terminal (or in a notebook) it is
tqdm's own bar. When standard error is neither (a log file, CI, a pipe), where
tqdm would show nothing (``disable=None``) or a stream of carriage returns, it
is a :class:`LogLines` that writes one plain line to standard error every
:data:`INTERVAL` seconds of work (and one at the end, when it wrote any), so
that a reproduction of several minutes is never silent.
"""

from __future__ import annotations

import sys
import time

#: Seconds between two log lines when standard error is not a terminal.
INTERVAL = 5.0


def _interactive(stream) -> bool:
    if "ipykernel" in sys.modules:  # a notebook: tqdm.auto draws a widget
        return True
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class LogLines:
    """A tqdm-like counter (``update``, ``set_postfix``, ``close``) that logs a line every ``interval`` seconds."""

    def __init__(self, total=None, desc="", unit="it", initial=0, interval=None, file=None):
        self.total, self.desc, self.unit, self.n = total, desc or "working", unit, int(initial)
        self.interval = INTERVAL if interval is None else float(interval)
        self.file = file
        self.postfix = ""
        self.t0 = self.last = time.monotonic()
        self.lines = 0
        self.closed = False

    def _write(self, done=False) -> None:
        out = self.file if self.file is not None else sys.stderr
        of = f"/{self.total}" if self.total is not None else ""
        tail = f", {self.postfix}" if self.postfix else ""
        state = "done" if done else "in progress"
        unit = "" if self.unit in ("it", "", None) else f" {self.unit}{'' if self.n == 1 else 's'}"
        print(f"mhdp: {self.desc}: {self.n}{of}{unit}, {time.monotonic() - self.t0:.0f} s, {state}{tail}",
              file=out, flush=True)
        self.lines += 1

    def update(self, n=1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.interval:
            self.last = now
            self._write()

    def set_postfix(self, refresh=True, **kw) -> None:
        self.postfix = ", ".join(f"{k} {v}" for k, v in kw.items())

    def close(self) -> None:
        if not self.closed and self.lines:
            self._write(done=True)
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def tqdm(*, total=None, desc="", unit="it", initial=0, leave=False, disable=None, **kw):
    """A progress bar on a terminal or in a notebook, plain log lines elsewhere; nothing with ``disable=True``."""
    if disable is True:
        from tqdm.auto import tqdm as bar

        return bar(total=total, desc=desc, unit=unit, initial=initial, leave=leave, disable=True)
    if _interactive(sys.stderr):
        from tqdm.auto import tqdm as bar

        return bar(total=total, desc=desc, unit=unit, initial=initial, leave=leave, disable=False, **kw)
    return LogLines(total=total, desc=desc, unit=unit, initial=initial)
