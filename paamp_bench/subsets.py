"""Nested sub-libraries for the library-size scaling family: the first M polytopes of a library.

A library's polytopes are stored in the order its builder added them (coverage-driven seeding:
each new region is grown at a point of W_d that no earlier one covers, near x0 and xf first), so
its first M polytopes are the library that builder would have returned with a budget of M. The
sub-libraries of one parent are nested (first-25 within first-50 within ...), which makes the
family a curve in M alone: the same system, method, seeds and certificate.

A sub-library keeps its parent's certificate lines and multipliers for its polytopes (the rows of
the first M polytopes keep their global indices, so nothing is renumbered but the lines); it is
re-checked when saved and when loaded, like every library. It is written as role `first-M`
(results/libraries/system-K-first-M.npz), so a grid entry selects it with "library": "first-M".
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from .certificate import Certificate
from .errors import InputError
from .library import PolytopeLibrary, library_path, load_library

FAMILY_SIZES = (25, 50, 100, 150)  # with the parent itself (m about 190-200) the family's largest member


def subset_role(size: int) -> str:
    return f"first-{int(size)}"


def nested_subset(parent: PolytopeLibrary, size: int) -> PolytopeLibrary:
    """The first `size` polytopes of `parent`, with their certificate lines and the parent's provenance."""
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 1 <= size < parent.m:
        raise InputError(f"a nested subset needs 1 <= size < m = {parent.m}, got {size!r}")
    sub = select_polytopes(parent, np.arange(size))
    sub.meta.update(subset_of=parent.meta.get("sha256", parent.sha256), subset_size=int(size),
                    parent_m=int(parent.m), method=f"{parent.meta.get('method', 'library')} (first {size})")
    return sub


def select_polytopes(parent: PolytopeLibrary, keep: np.ndarray) -> PolytopeLibrary:
    """The polytopes `keep` (increasing indices) of `parent`, in order, with their certificate lines (rows
    and polytopes renumbered) and the parent's meta without its hashes and m."""
    keep = np.asarray(keep, dtype=np.int64)
    if parent.certificate is None:
        raise InputError("the parent library has no certificate: load it with verify=True")
    if len(keep) == 0 or np.any(np.diff(keep) <= 0) or keep[0] < 0 or keep[-1] >= parent.m:
        raise InputError(f"polytopes to keep must be increasing indices in [0, {parent.m}), got {keep.tolist()}")
    lengths = np.diff(parent.row_start)
    kept_rows = np.concatenate([np.arange(parent.row_start[i], parent.row_start[i + 1]) for i in keep])
    new_row = np.full(len(parent.b), -1, dtype=np.int64)
    new_row[kept_rows] = np.arange(len(kept_rows))
    new_poly = np.full(parent.m, -1, dtype=np.int64)
    new_poly[keep] = np.arange(len(keep))
    cert = parent.certificate
    keep_line = new_poly[cert.cert_poly] >= 0
    new_line = np.cumsum(keep_line) - 1
    keep_y = keep_line[cert.cert_y_line]
    sub_cert = Certificate(new_poly[cert.cert_poly[keep_line]], cert.cert_time[keep_line],
                           cert.cert_normal[keep_line], cert.cert_offset[keep_line],
                           new_line[cert.cert_y_line[keep_y]].astype(np.int64),
                           new_row[cert.cert_y_row[keep_y]].astype(np.int64), cert.cert_y_val[keep_y])

    def pick(a):
        return None if a is None else np.asarray(a)[keep]

    meta = {k: v for k, v in parent.meta.items() if k not in ("sha256", "certificate_sha256", "extras_sha256", "m")}
    row_start = np.concatenate([[0], np.cumsum(lengths[keep])]).astype(np.int64)
    return replace(parent, A=parent.A[kept_rows], b=parent.b[kept_rows], row_start=row_start, meta=meta,
                   seeds=pick(parent.seeds), centres=pick(parent.centres), radii=pick(parent.radii),
                   certificates=pick(parent.certificates), band_slopes=pick(parent.band_slopes), path=None,
                   certificate=sub_cert, proven_bounds=None)


def write_subsets(system_id: int, sizes=FAMILY_SIZES, parent_role: str = "default") -> list[Path]:
    """Write the nested sub-libraries of one system's `parent_role` library; returns their paths."""
    parent = load_library(library_path(system_id, parent_role), system_id)
    out = []
    for size in sizes:
        if size >= parent.m:
            continue  # the parent itself is the family's largest member
        role = subset_role(size) if parent_role == "default" else f"{parent_role}-{subset_role(size)}"
        out.append(nested_subset(parent, size).save(library_path(system_id, role)))
    return out
