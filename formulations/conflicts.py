"""Conflict learning: nogoods from infeasible fixed-sequence LPs (eq. (7) with pi fixed).

The LP of a walk pi = (p_0, ..., p_{l-1}) has, in order (`FormulationBuilder.sequence_lp`), the two
x0 rows (state of segment 0 at t = 0), two continuity rows per junction s | s+1, the two xf rows
(segment l-1 at t = T) and then each segment's polytope rows; the columns are the segments' omegas
with the domain box as bounds. When it is infeasible, HiGHS (presolve off) returns a dual ray y. By
Farkas' lemma y proves infeasibility when, with d = A^T y,

    L(d) = sum_j min(d_j lo_j, d_j hi_j)  >  U(y) = sum_i max(y_i row_lo_i, y_i row_hi_i),

since every feasible x has L(d) <= d^T x = y^T A x <= U(y). The certificate's *window* is the span of
the segments its nonzero rows touch. A window that touches neither boundary row is infeasible
wherever its polytope sequence occurs in any walk on the same library (a segment's rows and the
continuity rows are the same at every position): a query-independent nogood. One that uses the x0
rows is an infeasible prefix for this x0, one that uses the xf rows an infeasible suffix for this xf.

Each nogood is proved by its own LP and accepted only if its Farkas margin (L - U) / (|y|_1 + |d|_1)
is at least MARGIN, a thousand times HiGHS's feasibility tolerance (1e-7): an LP feasible within
that tolerance on every row and bound has (L - U) <= 1e-7 (|y|_1 + |d|_1), so nothing infeasible
only at tolerance level becomes a nogood.

Which windows: the support of HiGHS's ray on the whole walk's LP spans the whole walk on most
candidates (it is a certificate, not a minimal one), and shrinking such a window a segment at a time
costs about five LPs per candidate (measured on system 2, l_max 9: 463 LPs for 73 candidates against
204 without learning). On the same query 110 of the first 150 candidates have an infeasible prefix
of two or three polytopes and the other 40 an infeasible suffix of two to four, and 61 pairs of
first polytopes cover them all, so `ConflictLP.conflict` scans prefixes from x0 and then suffixes to
xf, shortest first, and remembers the ones found feasible (`Memo`): the shortest infeasible one
is the nogood. A window shrunk from its ends is still one window; a deletion in the middle would
leave two.

Separating lines (option `separate`). Any multipliers y of a sequence LP say more than "this walk is
infeasible". Split their terms at a junction s | s+1: the rows and columns of P' = (p_0..p_s) alone
(its x0 rows, polytope rows and inner continuity rows) give, with y_J the junction rows' multipliers
and A_J their coefficients,

    (y_J^T A_J,near) omega_near = d_near^T omega_near - y_near^T A_near omega_near >= L_near - U_near = beta

for every feasible omega of P' (the same bound as Farkas' lemma, on one side of the LP). Every row that
touches P''s columns is on that side or in J, so d_near is d = A^T y on those columns, and beta is a
running sum of per-segment terms: one ray gives the bounds of every junction at once. On the junction,
A_J,near omega_near = -A_J,far omega_far, and -A_J,far^T y_J = H0^T a for the next segment's start-state
map H0, so every state z that P' reaches from x0 has a . z >= beta. A polytope q whose start-state
polygon X_0(S_q) (the mode graph's, exact to its refinement tolerance) lies in a . z < beta cannot
follow P' from this x0: P' + q is a nogood for every such q. The bound over the polygon is taken at the
vertices of the polygon pushed out by POLYGON_SLACK along every edge normal, which contains X_0(S_q)
whatever the direction a. Suffixes are the mirror image: X_f(S_q) against the start states from which
(p_{s+1}..) reaches xf. The lines come from the ray HiGHS returns for each infeasible candidate (no LP
of their own) and, with `learn`, from each conflict window's ray at its inner junction. They hold for
any y; a ray that proves the walk infeasible makes them cut where it matters.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import highspy
import numpy as np

from paamp_bench.lp import new_highs, pass_arrays

from .walks import WalkSearch

MARGIN = 1e-4  # relative Farkas margin a nogood needs (1e3 x HiGHS's primal feasibility tolerance)
# how far a mode-graph polygon is pushed out along its edge normals before a separating line may exclude
# it: 1e3 x the graph's refinement tolerance (1e-9) and 10 x HiGHS's feasibility tolerance of its
# support LPs, in state units (rad, rad/s)
POLYGON_SLACK = 1e-6


@dataclass(frozen=True)
class Window:
    """Segments first..last of a walk, with or without the walk's x0 and xf rows."""

    first: int
    last: int
    x0: bool
    xf: bool


def transpose_times(A, y: np.ndarray) -> np.ndarray:
    """A^T y for a CSR matrix A, in numpy alone (scipy's sparse product costs about 0.1 ms of call overhead
    on these LPs, more than the product)."""
    weights = A.data * np.repeat(y, np.diff(A.indptr))
    return np.bincount(A.indices, weights=weights, minlength=A.shape[1])


def farkas_terms(model, y: np.ndarray) -> tuple[float, np.ndarray | None, float]:
    """For the sign of the dual ray y that proves most on the LP `model` (rows row_lo <= A x <= row_hi,
    bounds col_lo <= x <= col_hi): (margin, ys, scale) with margin = (L - U) / scale,
    U = sum_i max(ys_i row_lo_i, ys_i row_hi_i), L = sum_j min(d_j col_lo_j, d_j col_hi_j), d = A^T ys,
    scale = |ys|_1 + |d|_1.
    Multipliers of the wrong sign on a one-sided row are set to zero first; margin -inf if neither
    sign proves anything."""
    best = (-np.inf, None, 0.0)
    for sign in (1.0, -1.0):
        ys = sign * np.asarray(y, dtype=float)
        ys = np.where(np.isinf(model.row_lo) & (ys < 0), 0.0, ys)
        ys = np.where(np.isinf(model.row_hi) & (ys > 0), 0.0, ys)
        d = transpose_times(model.A, ys)
        upper = np.zeros_like(ys)
        pos, neg = ys > 0, ys < 0
        upper[pos], upper[neg] = ys[pos] * model.row_hi[pos], ys[neg] * model.row_lo[neg]
        lower = np.minimum(d * model.col_lo, d * model.col_hi)
        scale = np.abs(ys).sum() + np.abs(d).sum()
        if scale > 0 and np.all(np.isfinite(upper)) and np.all(np.isfinite(lower)):
            margin = float((lower.sum() - upper.sum()) / scale)
            if margin > best[0]:
                best = (margin, ys, float(scale))
    return best


def farkas_margin(model, y: np.ndarray) -> float:
    """The relative Farkas margin (L - U) / (|y|_1 + |d|_1) of the dual ray y for the LP `model`."""
    return farkas_terms(model, y)[0]


@dataclass(frozen=True)
class BoundaryCertificate:
    """A prefix (suffix) window's Farkas ray with its boundary state z = x0 (xf) as a parameter.

    The boundary rows are equalities H z' = z, so they enter U(y) as y_b . z and nowhere else (A, the
    bounds and the other rows do not depend on z): the same ray proves the window infeasible from
    every x0 (to every xf) z with margin(z) = (offset - slope . z) / scale >= MARGIN. One query's
    conflict is thereby a nogood for every later query whose boundary state lies in that half-plane.
    """

    kind: str  # "prefix" or "suffix"
    sequence: tuple[int, ...]
    slope: tuple[float, float]
    offset: float
    scale: float

    @classmethod
    def of(cls, kind: str, sequence, model, ys: np.ndarray, lower_minus_upper: float, scale: float,
           rows: slice) -> "BoundaryCertificate":
        """From the ray ys (its sign chosen by `farkas_terms`) of the window LP `model`, whose boundary
        rows are `rows`: L - U at that LP is `lower_minus_upper`; the boundary's own term is moved out."""
        slope = ys[rows]
        z = model.row_hi[rows]  # the boundary state the window was proved for (row_lo == row_hi)
        return cls(kind, tuple(int(p) for p in sequence), (float(slope[0]), float(slope[1])),
                   float(lower_minus_upper + slope @ z), scale)


class CertificateBank:
    """A planner's boundary certificates of one kind (prefix or suffix), kept as one growing array so
    that a new query instantiates all of them with one matrix product."""

    def __init__(self) -> None:
        self.sequences: list[tuple[int, ...]] = []
        self._rows = np.empty((64, 4))  # slope (2), offset, scale

    def __len__(self) -> int:
        return len(self.sequences)

    def add(self, c: BoundaryCertificate) -> None:
        if len(self) == len(self._rows):
            self._rows = np.vstack([self._rows, np.empty_like(self._rows)])
        self._rows[len(self)] = (*c.slope, c.offset, c.scale)
        self.sequences.append(c.sequence)

    def holding_at(self, z) -> list[tuple[int, ...]]:
        """The sequences whose certificate proves them infeasible at boundary state z (margin >= MARGIN)."""
        rows = self._rows[:len(self)]
        margin = (rows[:, 2] - rows[:, :2] @ np.asarray(z, float)) / rows[:, 3]
        return [self.sequences[i] for i in np.flatnonzero(margin >= MARGIN)]


class ConflictLP:
    """Proves windows of a walk infeasible: one presolve-off Highs object, reused (the dual ray needs
    presolve off). `lps` counts the LPs it solved."""

    def __init__(self, builder) -> None:
        self.builder = builder
        self.rows = np.diff(builder.library.row_start)
        self.h = new_highs()
        self.h.setOptionValue("presolve", "off")
        self.lps = 0

    def model(self, walk, window: Window, x0, xf):
        """The sequence LP of walk[first..last], its x0 (xf) rows free unless the window keeps them."""
        part = list(walk[window.first:window.last + 1])
        m = self.builder.sequence_lp(part, x0, xf if window.xf else None)
        if not window.x0:  # free the x0 rows: the window starts mid-walk
            m.row_lo[:2], m.row_hi[:2] = -np.inf, np.inf
        return m

    def ray(self, model) -> np.ndarray | None:
        """Solve `model`; its dual ray if HiGHS proves it infeasible, else None."""
        pass_arrays(self.h, model.c, model.A, model.row_lo, model.row_hi, model.col_lo, model.col_hi)
        self.h.run()
        self.lps += 1
        if self.h.getModelStatus() != highspy.HighsModelStatus.kInfeasible:
            return None
        _, has_ray, y = self.h.getDualRay()
        return np.asarray(y, dtype=float) if has_ray else None

    def proved(self, walk, window: Window, x0, xf) -> BoundaryCertificate | bool:
        """Whether the window's own LP is infeasible with Farkas margin >= MARGIN; for a window with
        exactly one boundary its certificate with that boundary state as a parameter (truthy)."""
        model = self.model(walk, window, x0, xf)
        y = self.ray(model)
        if y is None:
            return False
        margin, ys, scale = farkas_terms(model, y)
        if margin < MARGIN:
            return False
        self.last_proof = (window, model, ys, scale)
        if window.x0 == window.xf:
            return True
        seq = walk[window.first:window.last + 1]
        rows = slice(0, 2) if window.x0 else slice(2 * len(seq), 2 * len(seq) + 2)
        return BoundaryCertificate.of("prefix" if window.x0 else "suffix", seq, model, ys, margin * scale, scale,
                                      rows)

    def conflict(self, walk, x0, xf, memo: "Memo") -> tuple[Window, BoundaryCertificate] | None:
        """The shortest infeasible prefix of an inadmissible walk (its LP with x0 and without xf), else
        its shortest infeasible suffix (with xf, without x0), each proved by its own LP's Farkas ray;
        None if neither exists (the conflict needs both ends: the walk alone, which no generator asks
        again). The window comes with its `BoundaryCertificate`, which a planner keeps for later
        queries. Prefixes and suffixes proved feasible before, in `memo`, are not solved again; a
        single polytope is feasible from x0 (to xf) by the graph's boundary edges, so the scan starts
        at two."""
        walk = [int(p) for p in walk]
        l = len(walk)
        for j in range(1, l):
            key = tuple(walk[:j + 1])
            if key not in memo.prefix_ok:
                certificate = self.proved(walk, Window(0, j, True, False), x0, xf)
                if certificate:
                    return Window(0, j, True, False), certificate
                memo.prefix_ok.add(key)  # feasible (or not proved: then simply not learned)
        for i in range(l - 2, -1, -1):
            key = tuple(walk[i:])
            if key not in memo.suffix_ok:
                certificate = self.proved(walk, Window(i, l - 1, False, True), x0, xf)
                if certificate:
                    return Window(i, l - 1, False, True), certificate
                memo.suffix_ok.add(key)
        return None

    def separating_line(self, window: Window, polygons: "PolygonBank") -> np.ndarray | None:
        """The polytopes q that the last proved window's ray separates from the feasible part beside its
        junction (module docstring): for a prefix window (0..j), every q with P' + q infeasible from this
        x0, P' = walk[:j]; for a suffix window (i..l-1), every q with q + walk[i+1:] infeasible to xf.
        A boolean mask over the library, or None if the window has one segment or no proof is at hand."""
        last = getattr(self, "last_proof", None)
        if last is None or last[0] != window or window.last == window.first or window.x0 == window.xf:
            return None
        _, model, ys, scale = last
        lines = self.junction_lines(model, ys, scale, polygons)
        if lines is None:
            return None
        after, before = lines
        return after[-1] if window.x0 else before[0]

    def junction_lines(self, model, ys: np.ndarray, scale: float, polygons: "PolygonBank"):
        """Every line one Farkas ray ys of a sequence LP (`FormulationBuilder.sequence_lp` row order:
        x0, continuity, xf if present, polytope rows) gives, at every junction s | s+1 (module docstring):
        (after, before), boolean (l - 1, m) arrays; after[s][q]: walk[:s+1] + q is infeasible from this
        x0; before[s][q]: q + walk[s+1:] is infeasible to this xf. Each follows from the ray's terms on one
        side of the junction alone, so it holds whether or not the ray proves the whole LP infeasible.
        None for one segment, or if the continuity rows are not maps of the states alone."""
        bounds = self.junction_bounds(model, ys)
        if bounds is None:
            return None
        a_after, beta_after, a_before, beta_before = bounds
        slack = 1e-9 * scale  # float rounding of the sums
        return (polygons.start_supports(a_after) < (beta_after - slack)[:, None],
                polygons.end_supports(a_before) < (beta_before - slack)[:, None])

    def junction_bounds(self, model, ys: np.ndarray):
        """The bounds behind `junction_lines`, junction by junction (rows s = 0..l-2): a_after[s] . z >=
        beta_after[s] for every end state z of walk[:s+1] from x0, a_before[s] . z >= beta_before[s] for
        every start state z of walk[s+1:] that reaches xf. None for one segment or unusable maps."""
        n = self.builder.n
        l = model.A.shape[1] // n
        if l < 2:
            return None
        sequence = np.asarray(model.info["sequence"], dtype=int)
        rows_of = self.rows[sequence]
        link = model.A.shape[0] - int(rows_of.sum())  # 2 l (no xf rows) or 2 l + 2
        d = transpose_times(model.A, ys)
        net = np.minimum(d * model.col_lo, d * model.col_hi).reshape(l, n).sum(axis=1)
        upper = np.zeros_like(ys)
        pos, neg = ys > 0, ys < 0
        upper[pos], upper[neg] = ys[pos] * model.row_hi[pos], ys[neg] * model.row_lo[neg]
        net -= np.add.reduceat(upper[link:], np.concatenate([[0], np.cumsum(rows_of)[:-1]]))
        u_x0, u_xf = upper[:2].sum(), upper[2 * l:link].sum()
        beta_after = np.cumsum(net)[:-1] - u_x0  # a . z >= beta on the end states walk[:s+1] reaches
        beta_before = np.cumsum(net[::-1])[::-1][1:] - u_xf  # on the start states from which walk[s+1:] reaches xf
        maps = self._junction_maps(model)
        if maps is None:
            return None
        Y = ys[2:2 * l].reshape(l - 1, 2)  # the continuity rows' multipliers, junction by junction
        return Y @ maps[0].T, beta_after, Y @ maps[1].T, beta_before

    def candidate_lines(self, h: highspy.Highs, walk, x0, xf, polygons: "PolygonBank") -> list:
        """The lines of an infeasible candidate's own Farkas ray, read off the Highs object that just
        solved its sequence LP (no LP of its own): [(kind, sequence, mask)], kind "after" for
        walk[:s+1] + q from x0, "before" for q + walk[s+1:] to xf; empty if HiGHS gives no ray."""
        if h.getModelStatus() != highspy.HighsModelStatus.kInfeasible:
            return []
        _, has_ray, y = h.getDualRay()
        if not has_ray:
            return []
        model = self.builder.sequence_lp(walk, x0, xf)  # the arrays that LP was given
        _, ys, scale = farkas_terms(model, np.asarray(y, dtype=float))
        lines = self.junction_lines(model, ys, scale, polygons) if ys is not None else None
        if lines is None:
            return []
        walk = [int(p) for p in walk]
        return [("after", walk[:s + 1], lines[0][s]) for s in range(len(walk) - 1)] + \
            [("before", walk[s + 1:], lines[1][s]) for s in range(len(walk) - 1)]

    def _junction_maps(self, model):
        """(M0, Mf), 2 x 2: a continuity row pair's functional -y^T A_J on the next segment's omega is
        H0^T (M0 y), on the previous one's HT^T (Mf y); None if a residual is above rounding."""
        if getattr(self, "_maps", None) is None:
            n, seg = self.builder.n, self.builder.library.system.segment
            J = model.A[2:4].toarray()
            maps = []
            for H, block in ((seg.H0, J[:, n:2 * n]), (seg.HT, J[:, :n])):
                M, *_ = np.linalg.lstsq(H.T, -block.T, rcond=None)
                ok = np.abs(H.T @ M + block.T).max() <= 1e-12 * (np.abs(block).max() + 1.0)
                maps.append(M if ok else None)
            self._maps = tuple(maps) if all(m is not None for m in maps) else ()
        return self._maps or None

    def generalise(self, walk, w: Window, x0, xf) -> Window:
        """A prefix or suffix window without its boundary rows, if that LP is still proved infeasible (a
        query-independent nogood, one LP); else w."""
        free = Window(w.first, w.last, False, False)
        return free if (w.x0 or w.xf) and self.proved(walk, free, x0, xf) else w


def pushed_out(polygon: np.ndarray, slack: float = POLYGON_SLACK) -> np.ndarray:
    """Vertices of a mode-graph polygon (CCW) with each edge's line moved outward by `slack`: the
    intersection of the half-planes its refinement confirmed, each widened by slack, so it contains the
    exact projection. Edges shorter than 1e-12 are dropped (the graph does not confirm them; the lines
    of their neighbours still bound the set). A segment or a point: its bounding box grown by slack."""
    P = np.asarray(polygon, dtype=float).reshape(-1, 2)
    if len(P) >= 3:
        e = np.roll(P, -1, axis=0) - P
        keep = np.hypot(e[:, 0], e[:, 1]) >= 1e-12
        P, e = P[keep], e[keep]
    if len(P) < 3:
        lo, hi = P.min(axis=0) - slack, P.max(axis=0) + slack
        return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    normal = np.column_stack([e[:, 1], -e[:, 0]]) / np.hypot(e[:, 0], e[:, 1])[:, None]  # outward (CCW)
    offset = (normal * P).sum(axis=1) + slack
    n_prev, c_prev = np.roll(normal, 1, axis=0), np.roll(offset, 1)  # vertex k joins edges k-1 and k
    det = n_prev[:, 0] * normal[:, 1] - n_prev[:, 1] * normal[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (c_prev * normal[:, 1] - offset * n_prev[:, 1]) / det
        y = (n_prev[:, 0] * offset - normal[:, 0] * c_prev) / det
    return np.column_stack([x, y])  # non-finite where neighbours are parallel: `PolygonBank` never separates it


class PolygonBank:
    """The mode graph's start (X_0) and end (X_f) polygons of every polytope, pushed out by POLYGON_SLACK
    and stacked, so that one matrix product gives every polytope's support in a direction."""

    def __init__(self, graph) -> None:
        self.graph = graph
        self._start = self._stack(graph.X0)
        self._end = self._stack(graph.Xf)

    @staticmethod
    def _stack(polygons) -> tuple[np.ndarray, np.ndarray]:
        pushed = [pushed_out(p) for p in polygons]
        first = np.concatenate([[0], np.cumsum([len(v) for v in pushed])[:-1]]).astype(int)
        V = np.vstack(pushed)
        bounded = np.logical_and.reduceat(np.isfinite(V).all(axis=1), first)
        return np.where(np.isfinite(V), V, 0.0), first, bounded

    @staticmethod
    def _supports(stack, directions: np.ndarray) -> np.ndarray:
        V, first, bounded = stack
        h = np.maximum.reduceat(V @ np.asarray(directions, dtype=float).T, first, axis=0).T
        return np.where(bounded[None, :], h, np.inf)

    def start_supports(self, directions) -> np.ndarray:
        """(k, m): max over X_0(S_q) of a . z, bounded above, for each direction a (rows) and polytope q."""
        return self._supports(self._start, np.atleast_2d(directions))

    def end_supports(self, directions) -> np.ndarray:
        """(k, m): max over X_f(S_q) of a . z, bounded above, for each direction a (rows) and polytope q."""
        return self._supports(self._end, np.atleast_2d(directions))


@dataclass
class Memo:
    """Prefixes from this x0 and suffixes to this xf whose LPs were found feasible (one query)."""

    prefix_ok: set = field(default_factory=set)
    suffix_ok: set = field(default_factory=set)

    @classmethod
    def recall(cls, store: dict, x0, xf) -> "Memo":
        """The feasible prefixes from this very x0 and suffixes to this xf kept in a planner's `store`
        (shared, so what this query finds stays for the next one with the same end)."""
        return cls(store.setdefault("prefix_ok", {}).setdefault(_end(x0), set()),
                   store.setdefault("suffix_ok", {}).setdefault(_end(xf), set()))


def _end(x) -> tuple[float, float]:
    """A boundary state as a dictionary key: prefix facts hold for exactly this x0 (suffix: this xf)."""
    return tuple(float(v) for v in x)


class RuledOut:
    """The polytopes that separating lines rule out after (or before) one sequence: a boolean mask over
    the library, with len the number ruled out (what a planner's memory counts)."""

    __slots__ = ("mask", "size")

    def __init__(self, mask: np.ndarray) -> None:
        self.mask, self.size = mask, int(mask.sum())

    def add(self, mask: np.ndarray) -> None:
        self.mask |= mask
        self.size = int(self.mask.sum())

    def __len__(self) -> int:
        return self.size

    def __contains__(self, q) -> bool:
        return bool(self.mask[q])

    def __iter__(self):
        return iter(np.flatnonzero(self.mask).tolist())


@dataclass
class Nogoods:
    """Learned nogoods: polytope sequences no admissible walk contains (`middle`, query-independent),
    starts no walk from this x0 has (`prefix`) and ends no walk to this xf has (`suffix`)."""

    middle: dict = field(default_factory=dict)   # last polytope -> set of tuples ending in it
    prefix: set = field(default_factory=set)
    suffix: set = field(default_factory=set)
    version: int = 0
    # separating lines: prefix P' -> the q with P' + q infeasible from this x0 (`RuledOut`), and
    # suffix Q' -> the q with q + Q' infeasible to this xf
    after: dict = field(default_factory=dict)
    before: dict = field(default_factory=dict)

    @classmethod
    def recall(cls, store: dict, x0, xf) -> "Nogoods":
        """The nogoods a planner's `store` holds for this query: every middle one (they hold for any
        query on the library), the prefixes learned from this very x0 and the suffixes to this xf.
        The sets are shared with the store, so what this query learns is kept for the next."""
        nogoods = cls(store.setdefault("middle", {}), store.setdefault("prefix", {}).setdefault(_end(x0), set()),
                      store.setdefault("suffix", {}).setdefault(_end(xf), set()),
                      after=store.setdefault("after", {}).setdefault(_end(x0), {}),
                      before=store.setdefault("before", {}).setdefault(_end(xf), {}))
        for kind, z in (("prefix", x0), ("suffix", xf)):
            bank = store.get(f"{kind}_certificates")
            if bank is not None:
                getattr(nogoods, kind).update(bank.holding_at(z))
        nogoods.version = nogoods.count()
        return nogoods

    @staticmethod
    def keep(store: dict, certificate: "BoundaryCertificate") -> None:
        """File a boundary certificate in a planner's store, for the queries after this one."""
        store.setdefault(f"{certificate.kind}_certificates", CertificateBank()).add(certificate)

    def add(self, walk, w: Window) -> tuple[str, tuple[int, ...]] | None:
        """Learn window w of walk; None (nothing learned) if it needs both x0 and xf: it then says only
        that this very walk is inadmissible, which no generator asks again."""
        if w.x0 and w.xf:
            return None
        seq = tuple(int(p) for p in walk[w.first:w.last + 1])
        kind = "prefix" if w.x0 else "suffix" if w.xf else "middle"
        if kind == "middle":
            self.middle.setdefault(seq[-1], set()).add(seq)
        else:
            getattr(self, kind).add(seq)
        self.version += 1
        return kind, seq

    def separate(self, kind: str, sequence, mask: np.ndarray) -> int:
        """Learn a separating line: with kind "after", sequence + q is infeasible for every q in mask
        (from this x0); with "before", q + sequence (to this xf). Returns how many q are new."""
        table = self.after if kind == "after" else self.before
        seq = tuple(int(p) for p in sequence)
        old = table.get(seq)
        before = 0 if old is None else len(old)
        if old is None:
            if mask.any():
                table[seq] = RuledOut(np.array(mask, dtype=bool))
        else:
            old.add(mask)
        added = (0 if seq not in table else len(table[seq])) - before
        if added:
            self.version += 1
        return added

    def count(self) -> int:
        return sum(len(v) for v in self.middle.values()) + len(self.prefix) + len(self.suffix)

    def ends_at(self, walk, end: int) -> bool:
        """Whether a middle nogood ends at position `end` of walk, or a prefix nogood is walk[:end+1]."""
        return self.closes(tuple(int(p) for p in walk[:end]), int(walk[end]))

    def closes(self, head: tuple, v: int, line=False) -> bool:
        """Whether head + (v,) ends in a nogood: it is a prefix nogood, a separating line after head rules
        v out, or a middle nogood ends it. `line`: the line after head if the caller has looked it up."""
        walk = head + (v,)
        if walk in self.prefix:
            return True
        if line is False:
            line = self.after.get(head) if head else None
        if line is not None and line.mask[v]:
            return True
        for seq in self.middle.get(v, ()):
            k = len(seq)
            if k <= len(walk) and walk[-k:] == seq:
                return True
        return False

    def blocks(self, walk, complete: bool) -> bool:
        """Whether a walk contains a nogood (a suffix nogood only if the walk is complete)."""
        walk = [int(p) for p in walk]
        if any(self.ends_at(walk, e) for e in range(len(walk))):
            return True
        if not complete:
            return False
        if any(tuple(walk[-len(s):]) == s for s in self.suffix if len(s) <= len(walk)):
            return True
        for i in range(len(walk) - 1):
            line = self.before.get(tuple(walk[i + 1:]))
            if line is not None and walk[i] in line:
                return True
        return False


@dataclass
class PrunedWalkSearch(WalkSearch):
    """`WalkSearch` that never extends a partial walk into a learned nogood (pruning at extension time:
    a walk whose newest polytope completes a middle or prefix nogood is not pushed). Walks pushed before
    a nogood was learned are checked in full when extended; complete walks are checked by the caller
    (`Nogoods.blocks(walk, complete=True)`), where suffix nogoods apply."""

    nogoods: Nogoods = field(default_factory=Nogoods)
    _version: list = field(default_factory=list)  # the nogoods' version when each node was pushed
    # what the children of one parent share, looked up once per (parent, nogoods version): siblings are
    # pushed one at a time, often in a row
    _parent: tuple = (None, -1)
    _head: tuple = ()
    _head_blocked: bool = False
    _line: object = None

    def _push(self, g: float, v: int, length: int, parent: int, complete: bool = False, key: tuple = (),
              sibling: tuple[int, int] = (-1, -1)) -> bool:
        ng = self.nogoods
        if not complete and ng.version:
            if self._parent != (parent, ng.version):
                self._look_at(parent)
            if self._head_blocked or ng.closes(self._head, int(v), self._line):
                self.stats["pruned"] = self.stats.get("pruned", 0) + 1
                return False
        super()._push(g, v, length, parent, complete, key, sibling)
        self._version.append(ng.version)
        return True

    def _look_at(self, parent: int) -> None:
        """The parent's walk, whether a nogood learned since it was pushed blocks it, and its line."""
        ng = self.nogoods
        self._parent = (parent, ng.version)
        self._head = tuple(self.walk(parent)) if parent >= 0 else ()
        fresh = parent < 0 or self._version[parent] == ng.version  # checked at this version when pushed
        self._head_blocked = not fresh and ng.blocks(list(self._head), False)
        self._line = ng.after.get(self._head) if self._head else None


class ConflictLearning:
    """What a formulation needs to learn from its infeasible sequence LPs (sts; a formulation that mixes
    this in has this module in its code identity): one `ConflictLP` per compiled library, reused."""

    def polygon_bank(self, graph) -> PolygonBank:
        """The mode graph's pushed-out polygons, stacked once per graph (part of the graph's build)."""
        cache = self.__dict__.setdefault("_polygon_banks", {})
        if cache.get(id(graph)) is None or cache[id(graph)].graph is not graph:
            cache[id(graph)] = PolygonBank(graph)
        return cache[id(graph)]

    def conflict_lp(self, builder) -> ConflictLP:
        cache = self.__dict__.setdefault("_conflict_lps", {})
        if cache.get(id(builder)) is None or cache[id(builder)].builder is not builder:
            cache[id(builder)] = ConflictLP(builder)
        return cache[id(builder)]
