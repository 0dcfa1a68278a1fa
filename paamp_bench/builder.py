"""The one sparse formulation builder: library + (x0, xf) + horizon -> LP/MILP arrays.

Every formulation compiles from here (sequence-then-solve's fixed-sequence
LP, big-M, convex hull, branch-and-bound), so the constraint assembly exists
once. The arrays describe

    min c.x  s.t.  row_lo <= A x <= row_hi,  col_lo <= x <= col_hi,  x_j integer for integrality_j = 1

with the segment parameters omega_s (s = 1..l) in the columns `omega_cols`.
Shared by all forms (paper eq. (7)):

    H(0) omega_1 = x0,   H(T) omega_l = xf             (boundary,  H_b omega = x_b)
    H(T) omega_s - H(0) omega_{s+1} = 0                (continuity, H_c omega = 0)

and the membership omega_s in S_{pi_s} is written as
- sequence LP: A_{pi_s} omega_s <= b_{pi_s} for a fixed sequence pi;
- big-M: A_i omega_s + M_i z_si <= b_i + M_i, sum_i z_si = 1, with a per-row
  M_i = max over the library's bounding box of A_i omega - b_i;
- convex hull: omega_s = sum_i omega_si, A_i omega_si <= b_i z_si,
  lo_i z_si <= omega_si <= hi_i z_si (lo_i, hi_i the bounding box of S_i),
  sum_i z_si = 1;
- graph-aware (either MILP): z_{s+1,j} <= sum_{i in pred(j)} z_si, which forbids
  every transition that is not an edge of the mode graph.

Big-M also gets, by default, the aggregated support rows

    sum_i lo_i(d) z_si <= d.omega_s <= sum_i hi_i(d) z_si   for d in D = [I_n; H(0); H(T)],

lo_i(d), hi_i(d) the min and max of d.omega over S_i. They are valid (one
z_si is 1) and cut the big-M relaxation down to the z-weighted bounding
boxes of the omegas and of the start and end states that the continuity rows
couple; the hull form implies them. `support_rows=False` gives the textbook
big-M.

Objectives: feasibility (the paper's CSP, c = 0), or effort,

    min sum_s sum_{k<N} |c_{s,k+1} - c_{s,k}|,

an upper bound on the integral of |qdd| over the plan (int_0^T |qdd| dt <=
sum_k |c_{k+1} - c_k| because qdd's Bernstein coefficients are N/T (c_{k+1} - c_k)
and each basis function integrates to T/N), linearised by columns
e_{s,k} >= +-(c_{s,k+1} - c_{s,k}).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import highspy
import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .library import PolytopeLibrary
from .lp import INF, PolytopeLP, new_highs, pass_arrays


OBJECTIVES = ("feasibility", "effort")
# objectives of the layered model (`free_end`): any plan of at most L segments, or the fewest segments
LAYERED_OBJECTIVES = ("feasibility", "segments")


def effort(omegas: np.ndarray) -> float:
    """The effort objective of a plan: sum over segments of sum_k |c_{k+1} - c_k|."""
    w = np.atleast_2d(np.asarray(omegas, dtype=float))
    return float(np.abs(np.diff(w[:, 1:], axis=1)).sum())


@dataclass
class ModelArrays:
    """One LP/MILP in array form, plus where the omegas and binaries sit."""

    c: np.ndarray
    A: sp.csr_matrix
    row_lo: np.ndarray
    row_hi: np.ndarray
    col_lo: np.ndarray
    col_hi: np.ndarray
    integrality: np.ndarray
    omega_cols: np.ndarray  # (l, n)
    z_cols: np.ndarray | None = None  # (l, m) for MILPs
    effort_cols: np.ndarray | None = None  # (l, n - 2) with the effort objective
    stop_cols: np.ndarray | None = None  # (l,) "the plan has ended before this segment" (free_end)
    form: str = "sequence"
    info: dict = field(default_factory=dict)

    @property
    def shape(self) -> dict:
        return {"rows": int(self.A.shape[0]), "cols": int(self.A.shape[1]),
                "binaries": int(self.integrality.sum()), "nonzeros": int(self.A.nnz)}


@dataclass
class JunctionArrays:
    """A fixed-sequence LP in junction coordinates (`FormulationBuilder.junction_lp`): G zeta <= r.

    G is kept as its raw CSR arrays (indptr, indices, data), which is what HiGHS takes; `G` builds the
    scipy matrix for whoever wants one.
    """

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    r: np.ndarray
    l: int
    nx: int  # junction-state unknowns (2 per free junction)
    nz: int  # interior parameters per segment
    x0: np.ndarray
    xf: np.ndarray | None
    K_inv: np.ndarray

    @property
    def ncol(self) -> int:
        return self.nx + self.nz * self.l

    @property
    def G(self) -> sp.csr_matrix:
        return sp.csr_matrix((self.data, self.indices, self.indptr), shape=(len(self.r), self.ncol))

    def omegas(self, zeta: np.ndarray) -> np.ndarray:
        """(l, n): omega_s = K^-1 [x_{s-1}; x_s; z_s] with x_0 = x0 and x_l = xf (or zeta's last state)."""
        l, nx = self.l, self.nx
        states = np.concatenate([self.x0, zeta[:nx]] + ([] if self.xf is None else [self.xf])).reshape(l + 1, 2)
        local = np.hstack([states[:-1], states[1:], zeta[nx:].reshape(l, self.nz)])
        return local @ self.K_inv.T


class FormulationBuilder:
    """Precomputes per-library blocks so that each model is a few numpy concatenations."""

    FEASIBILITY_TOL = 1e-7  # HiGHS's default primal feasibility tolerance, for LPs decided without it

    def __init__(self, library: PolytopeLibrary):
        self.library = library
        seg = library.system.segment
        self.n = library.n
        self.m = library.m
        self.H0 = seg.H0
        self.HT = seg.HT
        name = library.path or "library"
        if not (np.all(np.isfinite(library.A)) and np.all(np.isfinite(library.b))):
            raise InputError(f"{name}: the library contains NaN or inf; it cannot be compiled")
        self._csr = sp.csr_matrix(library.A)
        self._row_start = library.row_start
        # per-polytope CSR pieces, so that a sequence LP is a handful of concatenations
        self._blocks = []
        for i in range(self.m):
            blk = self._csr[self._row_start[i]:self._row_start[i + 1]]
            self._blocks.append((np.diff(blk.indptr), blk.indices.astype(np.int32), blk.data,
                                 library.b[self._row_start[i]:self._row_start[i + 1]]))
        self._linking_cache: dict = {}
        self._box = (library.system.box_lower, library.system.box_upper)

    def _check_bounded(self) -> None:
        lo, hi = self.bounding_boxes
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            bad = int(np.where(~np.all(np.isfinite(lo) & np.isfinite(hi), axis=1))[0][0])
            name = self.library.path or "library"
            raise InputError(f"{name}: polytope {bad} is unbounded or empty; big-M and hull need bounded sets")

    @cached_property
    def support_directions(self) -> np.ndarray:
        """D = [I_n; H(0); H(T)]: the coordinates and the two state maps that link segments."""
        return np.vstack([np.eye(self.n), self.H0, self.HT])

    @cached_property
    def support_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """min and max of D omega over each polytope, (m, n + 4) each: 2 (n + 4) LPs per polytope."""
        D = self.support_directions
        lo = np.empty((self.m, len(D)))
        hi = np.empty((self.m, len(D)))
        for i, (Ai, bi) in enumerate(self.library.polytopes()):
            lo[i], hi[i] = PolytopeLP(Ai, bi).ranges(D)
        return lo, hi

    @property
    def bounding_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-polytope axis-aligned bounding boxes (m, n) each (the first n support directions)."""
        lo, hi = self.support_ranges
        return lo[:, :self.n], hi[:, :self.n]

    @cached_property
    def union_box(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.bounding_boxes
        return lo.min(axis=0), hi.max(axis=0)

    @cached_property
    def big_m(self) -> np.ndarray:
        """Per-row M_r = max over the union's bounding box of A_r omega - b_r (>= 0)."""
        return self.big_m_over(*self.union_box)

    def big_m_over(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Per-row M_r = max over the box [lo, hi] of A_r omega - b_r (>= 0)."""
        A = self.library.A
        return np.maximum(np.maximum(A * hi, A * lo).sum(axis=1) - self.library.b, 0.0)

    def rest_point(self, xf) -> np.ndarray:
        """omega_f with H(0) omega_f = H(T) omega_f = xf (least norm): a segment that starts and ends at
        xf, the value of an ended layer of the layered model. InputError if none exists."""
        K = np.vstack([self.H0, self.HT])
        rhs = np.concatenate([xf, xf]).astype(float)
        w = np.linalg.lstsq(K, rhs, rcond=None)[0]
        if np.abs(K @ w - rhs).max() > 1e-9:
            raise InputError(f"no segment of order n = {self.n} starts and ends at xf = {np.asarray(xf).tolist()}: "
                             "the layered model needs one for its ended layers")
        return w

    # ---- shared rows -------------------------------------------------------------------------
    def _linking(self, l: int, omega_cols: np.ndarray, x0: np.ndarray, xf: np.ndarray):
        """Boundary and continuity rows (COO pieces) for omegas in `omega_cols` (l, n)."""
        n = self.n
        rows, cols, vals, rhs = [], [], [], []
        r = 0

        def put(mat: np.ndarray, seg_index: int, row0: int) -> None:
            rr, cc = np.nonzero(mat)
            rows.append(rr + row0)
            cols.append(omega_cols[seg_index][cc])
            vals.append(mat[rr, cc])

        put(self.H0, 0, r)
        rhs.append(np.asarray(x0, float))
        r += 2
        for s in range(l - 1):
            put(self.HT, s, r)
            put(-self.H0, s + 1, r)
            rhs.append(np.zeros(2))
            r += 2
        if xf is not None:
            put(self.HT, l - 1, r)
            rhs.append(np.asarray(xf, float))
            r += 2
        del n
        return (np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), np.concatenate(rhs), r)

    def _linking_csr(self, l: int, with_goal: bool):
        """Row lengths, column indices and values of the linking rows for l segments (cached)."""
        key = (l, with_goal)
        if key not in self._linking_cache:
            omega_cols = np.arange(l * self.n).reshape(l, self.n)
            rows, cols, vals, _, nrows = self._linking(l, omega_cols, np.zeros(2), np.zeros(2) if with_goal else None)
            A = sp.csr_matrix((vals, (rows, cols)), shape=(nrows, l * self.n))
            self._linking_cache[key] = (np.diff(A.indptr), A.indices.astype(np.int32), A.data)
        return self._linking_cache[key]

    # ---- fixed sequence (paper eq. (7) with pi fixed) -------------------------------------------
    def sequence_lp(self, sequence, x0, xf) -> ModelArrays:
        """The LP of a fixed sequence pi: omega_s in S_{pi_s}, linking rows.

        With xf None the final boundary row is left out: the LP is then
        feasible iff the forward reachable set of pi from x0 is non-empty
        (the runtime pre-condition of paper Sec. IV-A). Column bounds are the
        domain box, which contains every polytope.
        """
        seq = np.asarray(sequence, dtype=int)
        l = len(seq)
        if l == 0:
            raise InputError("a sequence needs at least one polytope")
        n = self.n
        lens, idx, val = self._linking_csr(l, xf is not None)
        blocks = [self._blocks[i] for i in seq]
        row_len = np.concatenate([lens] + [bk[0] for bk in blocks])
        indices = np.concatenate([idx] + [bk[1] + s * n for s, bk in enumerate(blocks)])
        data = np.concatenate([val] + [bk[2] for bk in blocks])
        b = np.concatenate([bk[3] for bk in blocks])
        indptr = np.concatenate([[0], np.cumsum(row_len)])
        rhs = np.concatenate([np.asarray(x0, float), np.zeros(2 * (l - 1))]
                             + ([np.asarray(xf, float)] if xf is not None else []))
        A = sp.csr_matrix((data, indices, indptr), shape=(len(row_len), l * n))
        row_lo = np.concatenate([rhs, np.full(len(b), -INF)])
        row_hi = np.concatenate([rhs, b])
        lo, hi = self._box
        return ModelArrays(np.zeros(l * n), A, row_lo, row_hi, np.tile(lo, l), np.tile(hi, l),
                           np.zeros(l * n, dtype=np.int8), np.arange(l * n).reshape(l, n), form="sequence",
                           info={"sequence": seq.tolist()})

    # ---- fixed sequence in junction coordinates --------------------------------------------------
    @cached_property
    def junction_map(self) -> np.ndarray:
        """K^-1, where K = [H(0); H(T); E] and E picks omega_2 .. omega_{n-3}: omega = K^-1 [x_a; x_b; z].

        A segment is fixed by its start state x_a, its end state x_b and n - 4 interior
        parameters z; K is a permutation of a triangular matrix with unit and T/(n-1) entries,
        so K^-1 is exact up to one rounding per entry.
        """
        n = self.n
        if n < 4:
            raise InputError(f"junction coordinates need n >= 4 parameters per segment, got n = {n}")
        E = np.eye(n)[2:n - 2]
        return np.linalg.inv(np.vstack([self.H0, self.HT, E]))

    @cached_property
    def _junction_blocks(self) -> list[dict]:
        """Per polytope, its rows in junction coordinates B = A K^-1 (rows, n) and b, cut four ways.

        Columns of B: start state (0:2), end state (2:4), interior (4:n). A segment first in the
        sequence has a fixed start, one last (with xf) a fixed end, so each position keeps its own
        columns: case 0 middle, 1 first, 2 last, 3 only. Each case stores its entries row-major and,
        per entry, the local column, whether it is a state column (shifted by 2 (s - 1)) or an
        interior one (shifted by nx + nz s). A polytope not inside the domain box (its bounding box,
        by 2 n LPs, leaves it) also gets the box rows lo <= omega <= hi, which the full form holds
        as column bounds.
        """
        n, nz = self.n, self.n - 4
        K_inv = self.junction_map
        lo_box, hi_box = self._box
        # per case: which columns of B it keeps, and their local unknowns (start 0:2, end 2:4 before the
        # shift; interiors 0:nz before theirs)
        keep_cols = [np.arange(n), np.arange(2, n), np.r_[0:2, 4:n], np.arange(4, n)]
        local = [np.r_[0:4, 0:nz], np.r_[2:4, 0:nz], np.r_[0:2, 0:nz], np.r_[0:nz]]
        out = []
        for Ai, bi in self.library.polytopes():
            lo, hi = PolytopeLP(Ai, bi).ranges(np.eye(n))
            if np.any(lo < lo_box - 1e-9) or np.any(hi > hi_box + 1e-9):
                Ai = np.vstack([Ai, np.eye(n), -np.eye(n)])
                bi = np.concatenate([bi, hi_box, -lo_box])
            B = np.asarray(Ai @ K_inv, dtype=float)
            rows = len(bi)
            cases = []
            for keep, loc in zip(keep_cols, local):
                interior = (np.arange(len(keep)) >= len(keep) - nz).astype(np.int32)
                cases.append((B[:, keep].ravel(), np.tile(loc.astype(np.int32), rows),
                              np.tile(1 - interior, rows), np.tile(interior, rows), len(keep)))
            out.append({"b": np.asarray(bi, dtype=float), "start": B[:, 0:2], "end": B[:, 2:4], "cases": cases})
        return out

    def junction_lp(self, sequence, x0, xf) -> "JunctionArrays":
        """The LP of a fixed sequence (eq. (7) with pi fixed) with the linking rows eliminated.

        Unknowns: the junction states x_1 .. x_{l-1} (and x_l when xf is None) and each segment's
        interior parameters z_s; segment s is omega_s = K^-1 [x_{s-1}; x_s; z_s] with x_0 = x0 and
        x_l = xf, so the boundary and continuity rows of `sequence_lp` hold by construction and only
        the polytope rows remain: G zeta <= r. Feasible iff `sequence_lp` is (same polytopes, same box).
        """
        seq = np.asarray(sequence, dtype=int)
        l = len(seq)
        if l == 0:
            raise InputError("a sequence needs at least one polytope")
        nz = self.n - 4
        free_end = xf is None
        nx = 2 * (l - 1 + free_end)
        blocks = [self._junction_blocks[i] for i in seq]
        case = np.zeros(l, dtype=int)
        case[0] = 1
        if not free_end:
            case[-1] += 2
        parts = [bk["cases"][c] for bk, c in zip(blocks, case)]
        sizes = [len(p[0]) for p in parts]
        rep = np.repeat(np.arange(l), sizes)
        indices = (np.concatenate([p[1] for p in parts]) + 2 * (rep - 1) * np.concatenate([p[2] for p in parts])
                   + (nx + nz * rep) * np.concatenate([p[3] for p in parts]))
        row_len = np.concatenate([np.full(len(bk["b"]), p[4], dtype=np.int32) for bk, p in zip(blocks, parts)])
        indptr = np.zeros(len(row_len) + 1, dtype=np.int32)
        np.cumsum(row_len, out=indptr[1:])
        x0 = np.asarray(x0, dtype=float)
        r = np.concatenate([bk["b"] for bk in blocks])
        r[:len(blocks[0]["b"])] -= blocks[0]["start"] @ x0
        if not free_end:
            xf = np.asarray(xf, dtype=float)
            r[len(r) - len(blocks[-1]["b"]):] -= blocks[-1]["end"] @ xf
        return JunctionArrays(indptr, indices.astype(np.int32), np.concatenate([p[0] for p in parts]), r, l, nx, nz,
                              x0, None if free_end else xf, self.junction_map)

    # ---- MILPs ------------------------------------------------------------------------------
    def milp(self, l: int, x0, xf, form: str = "bigm", predecessors: list[np.ndarray] | None = None,
             objective: str = "feasibility", support_rows: bool = True, free_end: bool = False) -> ModelArrays:
        """Big-M or convex-hull MILP over a horizon of l segments (optionally graph-aware).

        `objective` is feasibility or effort; `support_rows` adds the aggregated
        support rows to big-M (the hull implies them, so it ignores the flag).

        `free_end` (big-M only) makes l a most: the layered model over l layers in
        which the plan may end at any layer. Each layer gets one more disjunct, "ended"
        (binary e_s, sum_i z_si + e_s = 1), whose set is the point omega_f, a segment
        that starts and ends at xf (`rest_point`), written with its own big-M rows;
        e_1 = 0 and e_s <= e_{s+1}, so the ended layers are a suffix. The continuity rows
        and the goal row of layer l are kept: ended layers start and end at xf, so the
        last used layer ends at xf; they are not part of the plan, so no polytope rows
        hold them (the box and the M values are widened to contain omega_f). Its
        objectives are feasibility (any plan of at most l segments) and segments
        (min sum_s (1 - e_s): the fewest segments, the minimal horizon in one MILP).
        """
        if form not in ("bigm", "hull"):
            raise InputError(f"unknown MILP form {form!r}: choose bigm or hull")
        allowed = LAYERED_OBJECTIVES if free_end else OBJECTIVES
        if objective not in allowed:
            raise InputError(f"unknown objective {objective!r}: choose one of {', '.join(allowed)}")
        if free_end and form != "bigm":
            raise InputError("free_end (the layered model) is written for the big-M form only")
        if not isinstance(l, (int, np.integer)) or l < 1:
            raise InputError(f"horizon l must be a positive integer, got {l!r}")
        self._check_bounded()
        n, m = self.n, self.m
        lib = self.library
        omega_cols = np.arange(l * n).reshape(l, n)
        z_cols = l * n + np.arange(l * m).reshape(l, m)
        ncols = l * n + l * m
        if form == "hull":
            dis_cols = ncols + np.arange(l * m * n).reshape(l, m, n)
            ncols += l * m * n
        if objective == "effort":
            effort_cols = ncols + np.arange(l * (n - 2)).reshape(l, n - 2)
            ncols += l * (n - 2)
        stop_cols = ncols + np.arange(l) if free_end else None
        ncols += l if free_end else 0
        ulo, uhi = self.union_box
        big_m = self.big_m
        if free_end:  # ended layers sit at omega_f: the box and the M values must hold it too
            omega_f = self.rest_point(xf)
            ulo, uhi = np.minimum(ulo, omega_f), np.maximum(uhi, omega_f)
            big_m = self.big_m_over(ulo, uhi)
        lr, lc, lv, lrhs, r = self._linking(l, omega_cols, x0, xf)
        rows, cols, vals = [lr], [lc], [lv]
        lo_rows, hi_rows = [lrhs], [lrhs]
        R = lib.A.shape[0]
        coo = self._csr.tocoo()
        owner = lib.owner
        for s in range(l):
            if form == "bigm":
                # A_r omega_s + M_r z_{s,owner(r)} <= b_r + M_r
                rows += [coo.row + r, np.arange(R) + r]
                cols += [omega_cols[s][coo.col], z_cols[s][owner]]
                vals += [coo.data, big_m]
                lo_rows.append(np.full(R, -INF))
                hi_rows.append(lib.b + big_m)
                r += R
                if support_rows:
                    # D omega_s - sum_i hi_i(D) z_si <= 0 and D omega_s - sum_i lo_i(D) z_si >= 0
                    D = self.support_directions
                    slo, shi = self.support_ranges
                    k = len(D)
                    dr, dc = np.nonzero(D)
                    zr = np.repeat(np.arange(k), m)
                    zc = z_cols[s][np.tile(np.arange(m), k)]
                    rows += [dr + r, zr + r, dr + r + k, zr + r + k]
                    cols += [omega_cols[s][dc], zc, omega_cols[s][dc], zc]
                    vals += [D[dr, dc], -shi.T.ravel(), D[dr, dc], -slo.T.ravel()]
                    if free_end:  # the ended disjunct is the point omega_f: its support values are D omega_f
                        rows += [np.arange(k) + r, np.arange(k) + r + k]
                        cols += [np.full(k, stop_cols[s]), np.full(k, stop_cols[s])]
                        vals += [-(D @ omega_f), -(D @ omega_f)]
                    lo_rows += [np.full(k, -INF), np.zeros(k)]
                    hi_rows += [np.zeros(k), np.full(k, INF)]
                    r += 2 * k
            else:
                # A_r omega_{s,i} - b_r z_{s,i} <= 0
                rows += [coo.row + r, np.arange(R) + r]
                cols += [dis_cols[s][owner[coo.row], coo.col], z_cols[s][owner]]
                vals += [coo.data, -lib.b]
                lo_rows.append(np.full(R, -INF))
                hi_rows.append(np.zeros(R))
                r += R
                # omega_s - sum_i omega_si = 0
                rows += [np.arange(n) + r, np.repeat(np.arange(n), m) + r]
                cols += [omega_cols[s], dis_cols[s].T.ravel()]
                vals += [np.ones(n), -np.ones(n * m)]
                lo_rows.append(np.zeros(n))
                hi_rows.append(np.zeros(n))
                r += n
                # lo_i z_si <= omega_si <= hi_i z_si
                blo, bhi = self.bounding_boxes
                k = m * n
                ii = np.repeat(np.arange(m), n)
                rows += [np.arange(k) + r, np.arange(k) + r, np.arange(k) + r + k, np.arange(k) + r + k]
                cols += [dis_cols[s].ravel(), z_cols[s][ii], dis_cols[s].ravel(), z_cols[s][ii]]
                vals += [np.ones(k), -bhi.ravel(), -np.ones(k), blo.ravel()]
                lo_rows.append(np.full(2 * k, -INF))
                hi_rows.append(np.zeros(2 * k))
                r += 2 * k
            # exactly one polytope per segment (or the ended disjunct)
            rows.append(np.full(m + bool(free_end), r))
            cols.append(np.append(z_cols[s], stop_cols[s]) if free_end else z_cols[s])
            vals.append(np.ones(m + bool(free_end)))
            lo_rows.append(np.ones(1))
            hi_rows.append(np.ones(1))
            r += 1
        if free_end:
            r = self._ended_rows(omega_cols, stop_cols, omega_f, uhi - ulo, r, rows, cols, vals, lo_rows, hi_rows)
        if predecessors is not None:
            for s in range(l - 1):
                for j in range(m):
                    pred = np.asarray(predecessors[j], dtype=int)
                    rows += [np.full(1 + len(pred), r)]
                    cols += [np.concatenate([[z_cols[s + 1][j]], z_cols[s][pred]])]
                    vals += [np.concatenate([[1.0], -np.ones(len(pred))])]
                    lo_rows.append(np.full(1, -INF))
                    hi_rows.append(np.zeros(1))
                    r += 1
        if objective == "effort":
            # e_sk - (c_{s,k+1} - c_{s,k}) >= 0 and e_sk + (c_{s,k+1} - c_{s,k}) >= 0
            for sign in (-1.0, 1.0):
                k = l * (n - 2)
                rr = np.arange(k) + r
                rows += [rr, rr, rr]
                cols += [effort_cols.ravel(), omega_cols[:, 2:].ravel(), omega_cols[:, 1:-1].ravel()]
                vals += [np.ones(k), np.full(k, sign), np.full(k, -sign)]
                lo_rows.append(np.zeros(k))
                hi_rows.append(np.full(k, INF))
                r += k
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r, ncols))
        col_lo = np.concatenate([np.tile(ulo, l), np.zeros(l * m)])
        col_hi = np.concatenate([np.tile(uhi, l), np.ones(l * m)])
        integrality = np.concatenate([np.zeros(l * n, dtype=np.int8), np.ones(l * m, dtype=np.int8)])
        if form == "hull":
            blo, bhi = self.bounding_boxes
            col_lo = np.concatenate([col_lo, np.tile(np.minimum(blo, 0.0).ravel(), l)])
            col_hi = np.concatenate([col_hi, np.tile(np.maximum(bhi, 0.0).ravel(), l)])
            integrality = np.concatenate([integrality, np.zeros(l * m * n, dtype=np.int8)])
        if free_end:
            col_lo = np.concatenate([col_lo, np.zeros(l)])
            col_hi = np.concatenate([col_hi, np.zeros(1), np.ones(l - 1)])  # e_1 = 0: at least one segment
            integrality = np.concatenate([integrality, np.ones(l, dtype=np.int8)])
        c = np.zeros(ncols)
        if objective == "segments":
            c[stop_cols] = -1.0  # min sum_s (1 - e_s) = l - sum_s e_s
        if objective == "effort":
            # |c_{k+1} - c_k| <= 2 c_max bounds each e; the bound keeps the relaxation finite
            c[effort_cols.ravel()] = 1.0
            col_lo = np.concatenate([col_lo, np.zeros(effort_cols.size)])
            col_hi = np.concatenate([col_hi, np.full(effort_cols.size, 2.0 * lib.system.c_max)])
            integrality = np.concatenate([integrality, np.zeros(effort_cols.size, dtype=np.int8)])
        return ModelArrays(c, A, np.concatenate(lo_rows), np.concatenate(hi_rows), col_lo, col_hi,
                           integrality, omega_cols, z_cols, effort_cols if objective == "effort" else None,
                           stop_cols, form=form,
                           info={"l": l, "graph_aware": predecessors is not None, "objective": objective,
                                 "support_rows": bool(support_rows and form == "bigm"), "free_end": free_end})

    @staticmethod
    def _ended_rows(omega_cols, stop_cols, omega_f, width, r: int, rows, cols, vals, lo_rows, hi_rows) -> int:
        """The layered model's own rows (see `milp`): |omega_s - omega_f| <= width (1 - e_s), componentwise
        (width: the box's, so the rows are void when e_s = 0), and e_s - e_{s+1} <= 0. Returns the next row."""
        n = len(omega_f)
        for s in range(len(stop_cols)):
            for sign in (1.0, -1.0):  # sign (omega_s - omega_f) + width e_s <= width
                rows += [np.arange(n) + r, np.arange(n) + r]
                cols += [omega_cols[s], np.full(n, stop_cols[s])]
                vals += [np.full(n, sign), width]
                lo_rows.append(np.full(n, -INF))
                hi_rows.append(width + sign * omega_f)
                r += n
        for s in range(len(stop_cols) - 1):
            rows.append(np.full(2, r))
            cols.append(stop_cols[s:s + 2])
            vals.append(np.array([1.0, -1.0]))
            lo_rows.append(np.full(1, -INF))
            hi_rows.append(np.zeros(1))
            r += 1
        return r


class SequenceLP:
    """The fixed-sequence LP (eq. (7) with pi fixed) on one reused, presolve-off Highs object.

    `form` "junction" (the default) solves `FormulationBuilder.junction_lp`, G zeta <= r, through its
    dual, min r.y s.t. G^T y = 0, y >= 0, by primal simplex: y = 0 is feasible, the dual is bounded
    (optimum 0) iff the sequence is admissible, and zeta is then the dual's row duals (its reduced
    costs r - G zeta >= 0 are the polytope rows). The basis has one row per unknown (3 l - 2 for
    n = 5) instead of one per row of the full model, which measured here about halves the
    solve. "full" solves `sequence_lp` as it stands, for callers that read its Farkas ray
    in that model's row order (sts's separating lines), and for n = 3, where no junction
    coordinates exist.
    """

    def __init__(self, builder: "FormulationBuilder", presolve: str = "off", form: str = "junction"):
        if form not in ("junction", "full"):
            raise InputError(f"unknown sequence LP form {form!r}: choose junction or full")
        self.builder = builder
        self.form = form if builder.n >= 4 else "full"  # n = 3: H(0) and H(T) overdetermine a segment
        self.h = new_highs()
        self.h.setOptionValue("presolve", presolve)
        if self.form == "full":
            # measured on this library's sequence LPs: Dantzig pricing and no scaling are the fastest dual simplex
            self.h.setOptionValue("simplex_dual_edge_weight_strategy", 0)
        else:
            self.h.setOptionValue("simplex_strategy", 4)  # primal simplex on the dual
        self.h.setOptionValue("simplex_scale_strategy", 0)
        self.count = 0
        if self.form == "junction":
            builder._junction_blocks  # compile time: the per-polytope blocks, before any timed solve

    def solve(self, sequence, x0, xf) -> tuple[bool, np.ndarray | None]:
        """(admissible, omegas (l, n) or None). xf None tests only forward reachability from x0."""
        if self.form == "full":
            return self._solve_full(sequence, x0, xf)
        model = self.builder.junction_lp(sequence, x0, xf)
        self.count += 1
        r, ncol = model.r, model.ncol
        if ncol == 0:  # nothing free (n = 4, one segment from x0 to xf): the rows decide alone
            ok = bool(np.all(r >= -self.builder.FEASIBILITY_TOL))
            return ok, (model.omegas(np.zeros(0)) if ok else None)
        # G^T column-wise is G row-wise: HiGHS takes G's CSR arrays as the dual's columns
        nrow = len(r)
        status = self.h.passModel(nrow, ncol, len(model.data), 1, 1, 0.0, r, np.zeros(nrow), np.full(nrow, INF),
                                  np.zeros(ncol), np.zeros(ncol), model.indptr[:-1], model.indices, model.data,
                                  np.zeros(nrow, dtype=np.int32))
        if status == highspy.HighsStatus.kError:
            raise RuntimeError("HiGHS refused the dual sequence LP (passModel returned kError)")
        self.h.run()
        if self.h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return False, None
        zeta = np.asarray(self.h.getSolution().row_dual)
        return True, model.omegas(zeta)

    def _solve_full(self, sequence, x0, xf) -> tuple[bool, np.ndarray | None]:
        model = self.builder.sequence_lp(sequence, x0, xf)
        pass_arrays(self.h, model.c, model.A, model.row_lo, model.row_hi, model.col_lo, model.col_hi)
        self.h.run()
        self.count += 1
        if self.h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return False, None
        x = np.asarray(self.h.getSolution().col_value)
        return True, x[model.omega_cols]
