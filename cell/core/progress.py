"""Progress of a long verb on stderr: a bar with its rate and ETA redrawn in place on a terminal,
one plain line per interval when stderr is a file or a pipe. `quiet()` (--quiet or
CELL_NO_PROGRESS=1) silences it; stdout never carries it.

    with Progress("eval", total=128, unit="episodes") as bar:
        for ...:
            bar.update()                 # or bar.update(n), bar.set(done)
"""
from __future__ import annotations

import os
import sys
import time

LINE_EVERY_S = 30.0            # not a terminal: one line this often (and at the end)
DRAW_EVERY_S = 0.2             # a terminal: redrawn at most this often


def quiet() -> bool:
    return os.environ.get("CELL_NO_PROGRESS", "").strip() not in ("", "0")


def human(x: float) -> str:
    """12 -> '12', 10240 -> '10.2k', 3e6 -> '3M': totals that read at any size."""
    x = float(x)
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            v = x / div
            return f"{v:.1f}{suffix}".replace(".0" + suffix, suffix) if v < 100 else f"{v:.0f}{suffix}"
    return f"{x:.0f}" if x == int(x) else f"{x:.1f}"


def clock(s: float) -> str:
    if s != s or s == float("inf"):
        return "?"
    s = int(round(s))
    h, m = divmod(s, 3600)
    m, s = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    def __init__(self, label: str, total: float, unit: str = "", stream=None, enabled: bool | None = None,
                 start: float = 0.0, now=time.monotonic):
        self.label, self.total, self.unit = label, float(total), unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = (not quiet()) if enabled is None else enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.now = now
        self.t0 = now()
        self.start = self.done = float(start)       # a resumed run starts part-way: its rate counts from here
        self._drawn = self._lined = self.t0
        self.extra = ""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def update(self, n: float = 1.0, extra: str | None = None):
        self.set(self.done + n, extra)

    def set(self, done: float, extra: str | None = None):
        self.done = float(done)
        if extra is not None:
            self.extra = extra
        if not self.enabled:
            return
        t = self.now()
        if self.tty and t - self._drawn >= DRAW_EVERY_S:
            self._drawn = t
            self.stream.write("\r" + self.line() + "\033[K")
            self.stream.flush()
        elif not self.tty and t - self._lined >= LINE_EVERY_S:
            self._lined = t
            print(self.line(), file=self.stream, flush=True)

    def line(self) -> str:
        elapsed = self.now() - self.t0
        rate = (self.done - self.start) / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        frac = self.done / self.total if self.total > 0 else 1.0
        bar = "#" * int(min(1.0, frac) * 20)
        unit = f" {self.unit}" if self.unit else ""
        per = f"{human(rate) if rate >= 1 else f'{rate:.2f}'}{unit}/s"
        tail = f" | {self.extra}" if self.extra else ""
        return (f"{self.label} [{bar:20s}] {human(self.done)}/{human(self.total)}{unit} ({frac:.0%}) "
                f"{per} elapsed {clock(elapsed)} ETA {clock(left)}{tail}")

    def close(self):
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r" + self.line() + "\033[K\n")
            self.stream.flush()
        else:
            print(self.line(), file=self.stream, flush=True)
        self.enabled = False
