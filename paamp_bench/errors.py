"""Error types shared by every stage.

`InputError` is what a user can fix (a bad number, an unknown id, a damaged
file); the CLI prints its message on one line and exits with code 2.
"""

from __future__ import annotations

import math
from typing import Iterable


class InputError(ValueError):
    """Bad input from the user: the message names the field or the file."""


class LibraryError(InputError):
    """A polytope-library file that is missing, damaged, tampered or for another system."""


def require_finite(name: str, values: float | Iterable[float]) -> None:
    """Raise InputError naming `name` if any value is NaN or infinite."""
    try:
        items = list(values)  # type: ignore[arg-type]
    except TypeError:
        items = [values]
    for v in items:
        try:
            fv = float(v)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{name} must be a number, got {v!r}") from exc
        if not math.isfinite(fv):
            raise InputError(f"{name} must be finite, got {fv}")
