"""Progress of long work, one way for every command: tqdm's bar on a terminal, plain lines in a log.

A bar redraws itself with carriage returns, which a redirected log (a file, CI, `nohup`) keeps as one
unreadable line per run. Off a terminal, Progress writes one whole line at most every `every` seconds
and one at the end instead:

    recording: 120/4100 ep (3%), 12 s, about 400 s left, skipped=1
"""

from __future__ import annotations

import sys
import time

EVERY_S = 10.0  # a log line at most this often, off a terminal


class Progress:
    """`update(n)`, `set_postfix(**fields)`, `write(line)` (a line that does not break the bar) and
    `close()`, as tqdm has them; disabled, it shows nothing but `write`s still print."""

    def __init__(self, total: int, desc: str, unit: str = "it", enabled: bool = True, file=None,
                 every: float = EVERY_S):
        self.file = file or sys.stderr
        self.total, self.desc, self.unit, self.every = total, desc, unit, every
        self.enabled, self.n, self.postfix = enabled and total > 0, 0, {}
        self.t0 = self.shown = time.perf_counter()
        self.bar = None
        if self.enabled and _terminal(self.file):
            from tqdm import tqdm  # only where a bar is shown

            self.bar = tqdm(total=total, desc=desc, unit=unit, file=self.file, leave=False)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.bar is not None:
            self.bar.update(n)
        elif self.enabled and time.perf_counter() - self.shown >= self.every:
            self._line()

    def set_postfix(self, fields: dict | None = None, refresh: bool = True, **more) -> None:
        self.postfix = {**(fields or {}), **more}
        if self.bar is not None:
            self.bar.set_postfix(self.postfix, refresh=refresh)

    def write(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=self.file)
        else:
            print(line, file=self.file, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        elif self.enabled and self.n:
            self._line()
        self.enabled = False

    def _line(self) -> None:
        self.shown = now = time.perf_counter()
        spent = now - self.t0
        left = f", about {spent * (self.total - self.n) / self.n:.0f} s left" if 0 < self.n < self.total else ""
        fields = "".join(f", {k}={v}" for k, v in self.postfix.items())
        print(f"{self.desc}: {self.n}/{self.total} {self.unit} ({self.n / self.total:.0%}), {spent:.0f} s{left}{fields}",
              file=self.file, flush=True)


def _terminal(file) -> bool:
    try:
        return file.isatty()
    except (AttributeError, ValueError):  # a closed or file-like object without one
        return False


__all__ = ["EVERY_S", "Progress"]
