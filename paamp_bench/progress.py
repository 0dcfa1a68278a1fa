"""Progress bars (tqdm) on long work, quiet when stderr is not a terminal."""

from __future__ import annotations

import sys
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def progress_bar(items: Iterable[T], total: int | None = None, desc: str = "",
                 enable: bool | None = None) -> Iterable[T]:
    """Wrap `items` in a tqdm bar on stderr; enable=None means 'only on a terminal'."""
    if enable is None:
        enable = sys.stderr.isatty()
    return tqdm(items, total=total, desc=desc, disable=not enable, file=sys.stderr, leave=False)
