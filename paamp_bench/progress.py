"""Progress of long work: a tqdm bar on a terminal, one line per finished cell in a log."""

from __future__ import annotations

import sys
import time
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def progress_bar(items: Iterable[T], total: int | None = None, desc: str = "",
                 enable: bool | None = None) -> Iterable[T]:
    """Wrap `items` in a tqdm bar on stderr; enable=None means 'only on a terminal' (tqdm's disable=None)."""
    return tqdm(items, total=total, desc=desc, disable=None if enable is None else not enable, file=sys.stderr,
                leave=False)


class CellProgress:
    """run-all's progress: a bar on a terminal; elsewhere (CI, a log file) a line per finished cell."""

    def __init__(self, total: int, enable: bool | None = None):
        self.total = total
        self.count = 0
        self.start = time.monotonic()
        self.tty = sys.stderr.isatty() if enable is None else enable
        self.bar = tqdm(total=total, desc="run-all", file=sys.stderr, leave=False) if self.tty else None
        self.lines = enable is None and not self.tty

    def finished(self, label: str, result) -> None:
        self.count += 1
        if self.bar is not None:
            self.bar.update()
        elif self.lines:
            what = result.status
            if result.l is not None:
                what += f" l={result.l}"
            if result.k is not None:
                what += f" k={result.k}"
            if result.t_solve_ms is not None:
                what += f" t_solve {result.t_solve_ms:.1f} ms"
            print(f"[{self.count}/{self.total} {time.monotonic() - self.start:5.0f} s] {label}: {what}",
                  file=sys.stderr, flush=True)

    def skipped(self) -> None:
        self.count += 1
        if self.bar is not None:
            self.bar.update()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
