"""Small LP services on H-polytopes {x : A x <= b}, on highspy.

Every LP in the project goes through highspy: the decomposition's support
functions and Chebyshev balls here, and the formulation builder's models
(`paamp_bench.builder`). A Highs object is loaded once and only its costs or
bounds change between solves, which is what makes these LPs cheap.
"""

from __future__ import annotations

import contextlib
import os
import sys

import highspy
import numpy as np
import scipy.sparse as sp

INF = highspy.kHighsInf
_BANNER_SHOWN = False


@contextlib.contextmanager
def quiet_stdout():
    """Silence file descriptor 1 (HiGHS prints its banner from C++ on first use)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def new_highs(threads: int = 1) -> highspy.Highs:
    """A silent, single-threaded Highs (stdout stays clean for --json output)."""
    global _BANNER_SHOWN
    if not _BANNER_SHOWN:
        with quiet_stdout():
            h = highspy.Highs()
        _BANNER_SHOWN = True
    else:
        h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", threads)
    return h


def highs_version() -> str:
    """The highspy/HiGHS version string, e.g. '1.16.0'."""
    return str(new_highs().version())


def highs_lp(
    cost: np.ndarray,
    A: sp.spmatrix | np.ndarray,
    row_lower: np.ndarray,
    row_upper: np.ndarray,
    col_lower: np.ndarray,
    col_upper: np.ndarray,
    integrality: np.ndarray | None = None,
    maximize: bool = False,
) -> highspy.HighsLp:
    """A HighsLp (row-wise CSR) from dense or sparse arrays."""
    A = sp.csr_matrix(A)
    lp = highspy.HighsLp()
    lp.num_col_ = A.shape[1]
    lp.num_row_ = A.shape[0]
    lp.col_cost_ = np.asarray(cost, dtype=float)
    lp.col_lower_ = np.asarray(col_lower, dtype=float)
    lp.col_upper_ = np.asarray(col_upper, dtype=float)
    lp.row_lower_ = np.asarray(row_lower, dtype=float)
    lp.row_upper_ = np.asarray(row_upper, dtype=float)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
    lp.a_matrix_.start_ = A.indptr.astype(np.int32)
    lp.a_matrix_.index_ = A.indices.astype(np.int32)
    lp.a_matrix_.value_ = A.data.astype(float)
    lp.sense_ = highspy.ObjSense.kMaximize if maximize else highspy.ObjSense.kMinimize
    if integrality is not None:
        lp.integrality_ = [highspy.HighsVarType(int(v)) for v in integrality]
    return lp


def pass_arrays(h: highspy.Highs, cost: np.ndarray, A: sp.csr_matrix, row_lower: np.ndarray,
                row_upper: np.ndarray, col_lower: np.ndarray, col_upper: np.ndarray,
                integrality: np.ndarray | None = None) -> None:
    """Load a minimisation model into `h` through highspy's array overload of passModel.

    Measured on sequence LPs of about 340 rows x 30 columns: the HighsLp
    attribute path spends about 0.3 ms per model converting arrays, this one
    almost nothing.
    """
    ncol = A.shape[1]
    integ = np.zeros(ncol, dtype=np.int32) if integrality is None else np.asarray(integrality, dtype=np.int32)
    status = h.passModel(ncol, A.shape[0], A.nnz, 2, 1, 0.0, cost, col_lower, col_upper, row_lower, row_upper,
                         A.indptr[:-1].astype(np.int32), A.indices.astype(np.int32), A.data, integ)
    if status == highspy.HighsStatus.kError:
        raise RuntimeError("HiGHS refused the model (passModel returned kError)")


class PolytopeLP:
    """A Highs object loaded with {x : A x <= b} (free columns), for repeated objectives."""

    def __init__(self, A: np.ndarray, b: np.ndarray):
        self.A = np.asarray(A, dtype=float)
        self.b = np.asarray(b, dtype=float)
        self.n = self.A.shape[1]
        self.h = new_highs()
        self.h.setOptionValue("presolve", "off")
        lp = highs_lp(np.zeros(self.n), self.A, np.full(len(self.b), -INF), self.b,
                      np.full(self.n, -INF), np.full(self.n, INF), maximize=True)
        self.h.passModel(lp)
        self._idx = np.arange(self.n, dtype=np.int32)

    def maximise(self, c: np.ndarray) -> tuple[str, float, np.ndarray | None]:
        """(status, max c.x, argmax) with status in optimal / infeasible / unbounded / error."""
        self.h.changeColsCost(self.n, self._idx, np.asarray(c, dtype=float))
        self.h.run()
        status = self.h.getModelStatus()
        if status == highspy.HighsModelStatus.kOptimal:
            x = np.array(self.h.getSolution().col_value)
            return "optimal", float(self.h.getInfo().objective_function_value), x
        if status == highspy.HighsModelStatus.kInfeasible:
            return "infeasible", -np.inf, None
        if status in (highspy.HighsModelStatus.kUnbounded, highspy.HighsModelStatus.kUnboundedOrInfeasible):
            return "unbounded", np.inf, None
        return "error", np.nan, None

    def support(self, C: np.ndarray) -> np.ndarray:
        """h_P(c) = max_{x in P} c.x for every row c of C (inf if unbounded, -inf if empty)."""
        C = np.atleast_2d(C)
        return np.array([self.maximise(c)[1] for c in C])

    def ranges(self, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) of c.x over P for every row c of C."""
        return -self.support(-C), self.support(C)


def chebyshev_ball(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Centre and radius of the largest ball in {A x <= b}: max r s.t. A x + r |a_i| <= b.

    Radius 0 for a flat or empty set (centre None if empty), inf if unbounded.
    """
    A = np.asarray(A, dtype=float)
    norms = np.linalg.norm(A, axis=1)
    ext = np.hstack([A, norms[:, None]])
    lp = PolytopeLP(np.vstack([ext, -np.eye(A.shape[1] + 1)[-1:]]), np.concatenate([b, [0.0]]))
    c = np.zeros(A.shape[1] + 1)
    c[-1] = 1.0
    status, r, x = lp.maximise(c)
    if status == "infeasible":
        return None, 0.0
    if status == "unbounded":
        return None, np.inf
    if status != "optimal":
        return None, 0.0
    return x[:-1], max(r, 0.0)


def remove_redundant(A: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Drop rows implied by the others: row i is redundant if max a_i.x over the rest is <= b_i.

    Rows are first normalised to unit length and exact duplicates merged. Each
    row is tested against the rows kept so far plus the untested ones, so two
    identical rows cannot both be removed.
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    norms = np.linalg.norm(A, axis=1)
    keep_nz = norms > 1e-14
    A, b = A[keep_nz] / norms[keep_nz, None], b[keep_nz] / norms[keep_nz]
    # merge parallel duplicates, keeping the tightest offset
    key = np.round(A, 12)
    order = np.lexsort(np.vstack([b, key.T[::-1]]))  # by row, then tightest b first
    A, b, key = A[order], b[order], key[order]
    first = np.ones(len(A), dtype=bool)
    first[1:] = np.any(key[1:] != key[:-1], axis=1)
    A, b = A[first], b[first]
    lp = PolytopeLP(A, b)
    active = np.ones(len(A), dtype=bool)
    for i in range(len(A)):
        lp.h.changeRowBounds(i, -INF, b[i] + 1.0)
        status, value, _ = lp.maximise(A[i])
        if status == "optimal" and value <= b[i] + tol:
            active[i] = False
            lp.h.changeRowBounds(i, -INF, INF)
        else:
            lp.h.changeRowBounds(i, -INF, b[i])
    return A[active], b[active]
