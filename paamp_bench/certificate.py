"""The stored soundness certificate of a library, re-checked on load by matrix products (docs/formats.md,
"The certificate").

At a time t the torque depends on omega only through the plane point (q, qdd) = S_t omega,
S_t = [h_t; g_t], and u = m l^2 qdd + m g l sin(q). A certificate line for polytope P = {A omega <= b}
at time t is a 2-D half-plane nu . (q, qdd) <= c with multipliers y >= 0 on P's rows such that

    A^T y = S_t^T nu   and   b^T y <= c,

so every omega in P satisfies nu . S_t omega = y^T A omega <= y^T b <= c (LP duality, Farkas' lemma):
the half-plane contains P's shadow. The lines of (P, t) bound a polygon Q ⊇ S_t P, and the exact
extremes of u over Q (`polygon_torque_range`: on each edge u is a line plus a sine, maximised in
closed form) bound u over P at t. A certificate is accepted when every polygon is bounded and
inside the torque band, after each line's offset is loosened by what the floating-point residual
r = A^T y - S_t^T nu can change over the domain box (|r . omega| <= sum_j |r_j| max|box_j|).

Checking needs no LP: one sparse product for A^T y and b^T y, then 2-D geometry. What is proved is
|u(t, omega)| <= bound for every omega in P at each stored time t (the d samples), exactly up to
floating-point rounding in the 2-D step (about 1e-12 Nm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

CERT_ARRAYS = ("cert_poly", "cert_time", "cert_normal", "cert_offset", "cert_y_line", "cert_y_row", "cert_y_val")


def convex_chain(points: np.ndarray, upper: bool) -> np.ndarray:
    """The upper (or lower) convex chain of 2-D points, left to right (Andrew's monotone chain)."""
    sign = 1.0 if upper else -1.0
    pts = points[np.lexsort((sign * points[:, 1], points[:, 0]))][::-1]  # by x, best y first within an x
    pts = pts[np.unique(pts[:, 0], return_index=True)[1]]  # one point per x: the highest (lowest)
    out: list[np.ndarray] = []
    for p in pts:
        while len(out) >= 2:
            (ax, ay), (bx, by) = out[-2], out[-1]
            cross = (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)
            if sign * cross >= 0:  # b is not strictly outside the chord a-p: drop it
                out.pop()
            else:
                break
        out.append(p)
    return np.array(out)


def chain_extreme(chain: np.ndarray, inertia: float, gravity: float, upper: bool) -> tuple[float, float]:
    """max (upper) or min (lower) of inertia F(theta) + gravity sin(theta) along a piecewise-linear chain.

    On a piece of slope s the derivative is inertia s + gravity cos(theta): the extremes sit at the ends
    of the piece or where cos(theta) = -inertia s / gravity, theta = +-arccos(.) + 2 pi j inside the
    piece (a piece may be wider than 2 pi). Returns (value, theta)."""
    sign = 1.0 if upper else -1.0
    th, F = chain[:, 0], chain[:, 1]
    vals = sign * (inertia * F + gravity * np.sin(th))
    i = int(np.argmax(vals))
    best_val, best_theta = float(vals[i]), float(th[i])
    for (a, fa), (b, fb) in zip(chain[:-1], chain[1:]):
        s = (fb - fa) / (b - a)
        c = -inertia * s / gravity
        if abs(c) > 1.0:
            continue  # monotone on the piece: the ends decide
        base = np.arccos(c)
        for j in range(int(np.floor(a / (2 * np.pi))) - 1, int(np.ceil(b / (2 * np.pi))) + 1):
            for theta in (base + 2 * np.pi * j, -base + 2 * np.pi * j):
                if a < theta < b:
                    v = sign * (inertia * (fa + s * (theta - a)) + gravity * np.sin(theta))
                    if v > best_val:
                        best_val, best_theta = float(v), float(theta)
    return sign * best_val, best_theta


def lines_to_vertices(normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Vertices of {p : normals p <= offsets} (2-D): every pairwise intersection that satisfies all
    lines to 1e-9 relative to the offsets. Meaningful for a bounded polygon (`positively_spanning`)."""
    N, c = np.asarray(normals, float), np.asarray(offsets, float)
    i, j = np.triu_indices(len(c), 1)
    det = N[i, 0] * N[j, 1] - N[i, 1] * N[j, 0]
    ok = np.abs(det) > 1e-12
    i, j, det = i[ok], j[ok], det[ok]
    pts = np.column_stack([(c[i] * N[j, 1] - c[j] * N[i, 1]) / det, (N[i, 0] * c[j] - N[j, 0] * c[i]) / det])
    keep = np.all(pts @ N.T <= c + 1e-9 * (1.0 + np.abs(c)), axis=1)
    return pts[keep]


def positively_spanning(normals: np.ndarray) -> bool:
    """True if the normals' cone is the whole plane (every gap between their angles is < pi), i.e. the
    polygon they bound is bounded whatever the offsets."""
    if len(normals) < 3:
        return False
    ang = np.sort(np.arctan2(normals[:, 1], normals[:, 0]))
    gaps = np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))
    return bool(gaps.max() < np.pi - 1e-9)


def polygon_torque_range(vertices: np.ndarray, inertia: float, gravity: float) -> tuple[float, float, float, float]:
    """(max u, its q, min u, its q) of u = inertia qdd + gravity sin(q) over the convex polygon, exactly:
    the max lies on the upper chain, the min on the lower chain."""
    hi, q_hi = chain_extreme(convex_chain(vertices, True), inertia, gravity, True)
    lo, q_lo = chain_extreme(convex_chain(vertices, False), inertia, gravity, False)
    return hi, q_hi, lo, q_lo


@dataclass(frozen=True)
class Certificate:
    """Certificate lines of a whole library (L lines, K multipliers), as stored in its file.

    Line j belongs to polytope cert_poly[j] at time cert_time[j] (s): cert_normal[j] . (q, qdd) <=
    cert_offset[j]. Multiplier k is y = cert_y_val[k] >= 0 on the library's row cert_y_row[k] (a global
    row index, which must be a row of that polytope) for line cert_y_line[k]."""

    cert_poly: np.ndarray  # int64 (L,)
    cert_time: np.ndarray  # float64 (L,)
    cert_normal: np.ndarray  # float64 (L, 2)
    cert_offset: np.ndarray  # float64 (L,)
    cert_y_line: np.ndarray  # int64 (K,)
    cert_y_row: np.ndarray  # int64 (K,)
    cert_y_val: np.ndarray  # float64 (K,)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in CERT_ARRAYS}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "Certificate":
        return cls(**{k: np.asarray(arrays[k]) for k in CERT_ARRAYS})


class CertificateError(ValueError):
    """A stored certificate that does not prove what it claims (the message says what failed)."""


def check_certificate(cert: Certificate, system, A: np.ndarray, b: np.ndarray, row_start: np.ndarray,
                      by_time: bool = False):
    """Re-check a stored certificate; returns the proven bound on max |u| over each polytope at its
    certified times (m,), or, if `by_time`, (that, the certified times (T,), the bound per polytope and
    time (m, T), -inf where a polytope has no lines at a time). Raises CertificateError naming the
    first failure."""
    L, m = len(cert.cert_offset), len(row_start) - 1
    shapes_ok = (cert.cert_normal.shape == (L, 2) and len(cert.cert_poly) == L and len(cert.cert_time) == L
                 and len(cert.cert_y_row) == len(cert.cert_y_line) == len(cert.cert_y_val))
    if not shapes_ok:
        raise CertificateError("certificate arrays have inconsistent shapes")
    if L == 0 or np.any(cert.cert_poly < 0) or np.any(cert.cert_poly >= m):
        raise CertificateError("certificate lines name polytopes that do not exist")
    yl, yr, yv = cert.cert_y_line, cert.cert_y_row, cert.cert_y_val
    if np.any(yl < 0) or np.any(yl >= L) or np.any(yr < 0) or np.any(yr >= len(b)):
        raise CertificateError("certificate multipliers name lines or rows that do not exist")
    if np.any(yv < 0) or not np.all(np.isfinite(yv)):
        raise CertificateError("a certificate multiplier is negative or not finite")
    owner = np.repeat(np.arange(m), np.diff(row_start))
    if np.any(owner[yr] != cert.cert_poly[yl]):
        raise CertificateError("a certificate multiplier uses a row of another polytope")
    Y = sp.csr_matrix((yv, (yl, yr)), shape=(L, len(b)))
    seg = system.segment
    times, inverse = np.unique(cert.cert_time, return_inverse=True)
    H, G = seg.q_rows(times), seg.qdd_rows(times)
    target = cert.cert_normal[:, :1] * H[inverse] + cert.cert_normal[:, 1:] * G[inverse]  # S_t^T nu
    residual = np.asarray(Y @ A) - target
    box = np.maximum(np.abs(system.box_lower), np.abs(system.box_upper))
    offsets = np.asarray(Y @ b) + np.abs(residual) @ box
    if np.any(offsets > cert.cert_offset + 1e-9 * (1.0 + np.abs(cert.cert_offset))):
        j = int(np.argmax(offsets - cert.cert_offset))
        raise CertificateError(f"line {j} of polytope {cert.cert_poly[j]}: its multipliers prove offset "
                               f"{offsets[j]:.12g}, not the stored {cert.cert_offset[j]:.12g}")
    p = system.pendulum
    table = np.full((m, len(times)), -np.inf)
    order = np.lexsort((inverse, cert.cert_poly))
    keys = np.column_stack([cert.cert_poly[order], inverse[order]])
    cuts = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
    for group in np.split(order, cuts):
        i, t = int(cert.cert_poly[group[0]]), float(times[inverse[group[0]]])
        N, c = cert.cert_normal[group], offsets[group]
        if not positively_spanning(N):
            raise CertificateError(f"polytope {i} at t = {t:g}: the certificate polygon is unbounded")
        verts = lines_to_vertices(N, c)
        if len(verts) == 0:
            raise CertificateError(f"polytope {i} at t = {t:g}: the certificate polygon is empty")
        hi, _, lo, _ = polygon_torque_range(verts, p.inertia, p.gravity_torque)
        table[i, inverse[group[0]]] = max(hi, -lo)
    bound = table.max(axis=1)
    if np.any(~np.isfinite(bound)):
        raise CertificateError(f"polytope {int(np.argmin(np.isfinite(bound)))} has no certificate lines")
    return (bound, times, table) if by_time else bound


def certified_times(cert: Certificate, m: int) -> list[np.ndarray]:
    """The times each polytope is certified at."""
    return [np.unique(cert.cert_time[cert.cert_poly == i]) for i in range(m)]
