"""The committed polytope libraries: loadable, sound, certified, covering x0 and xf; bad files refused."""

import json
import shutil

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

import handbuilt

from paamp_bench.certify import certificate
from paamp_bench.errors import LibraryError
from paamp_bench.library import (default_library_path, library_stats, load_library, reaches,
                                 sample_polytope)
from paamp_bench.lp import chebyshev_ball, remove_redundant
from paamp_bench.systems import SYSTEMS, get_system

X0, XF = np.zeros(2), np.array([np.pi, 0.0])


@pytest.mark.parametrize("sid", sorted(SYSTEMS))
def test_library_covers_x0_and_xf(libraries, sid):
    lib = libraries[sid]
    assert lib.m >= 20
    assert len(reaches(lib, X0, at_end=False)) > 0
    assert len(reaches(lib, XF, at_end=True)) > 0


@pytest.mark.parametrize("sid", sorted(SYSTEMS))
@pytest.mark.parametrize("role", ["default", "paper", "certified-band", "iris"])
def test_soundness_by_sampling_inside_polytopes(libraries, sid, role):
    """At least 1e5 hit-and-run points inside the polytopes all respect |u(t_k)| <= u_max (sampling
    confirms what the certificate proves)."""
    from paamp_bench.library import library_path

    lib = libraries[sid] if role == "default" else load_library(library_path(sid, role), sid)
    rng = np.random.default_rng(sid)
    per = int(np.ceil(100_000 / lib.m))
    worst = 0.0
    total = 0
    for i in range(lib.m):
        Ai, bi = lib.polytope(i)
        pts = sample_polytope(Ai, bi, per, rng, lib.centres[i])
        assert np.all(pts @ Ai.T <= bi + 1e-9)
        worst = max(worst, float(lib.system.segment.max_abs_torque(pts).max()))
        total += len(pts)
    assert total >= 100_000
    assert worst <= lib.system.u_max


@pytest.mark.parametrize("sid", sorted(SYSTEMS))
def test_chord_band_certificates_reverified(libraries, sid):
    """A second, independent proof for band polytopes: re-derive each chord-band bound from the polytope
    and its stored slopes (LPs), beside what the stored certificate proves on load (no LP)."""
    from paamp_bench.library import library_path

    lib = load_library(library_path(sid, "certified-band"), sid)
    # built on another CPU, the claimed bounds and the ones proved here agree to rounding (1e-15 measured)
    assert lib.proven_bounds is not None
    np.testing.assert_allclose(lib.proven_bounds, lib.certificates, rtol=handbuilt.ROUNDING, atol=0)
    for i in range(lib.m):
        Ai, bi = lib.polytope(i)
        bound, _ = certificate(lib.system, Ai, bi, lib.band_slopes[i])
        assert bound <= lib.system.u_max


def test_certificate_is_a_true_upper_bound(libraries, rng):
    """The certificate bounds the sampled torque from above, and is not absurdly loose."""
    lib = libraries[3]
    for i in range(0, lib.m, 7):
        Ai, bi = lib.polytope(i)
        pts = sample_polytope(Ai, bi, 2000, rng, lib.centres[i])
        sampled = lib.system.segment.max_abs_torque(pts).max()
        assert sampled <= lib.certificates[i] + 1e-12
        assert lib.certificates[i] <= sampled + 0.5


def _facets(A, b, interior):
    """Indices of the rows of {A x <= b} that are facets, by Qhull: the vertices of the polar set's hull
    (row i maps to the dual point a_i / (b_i - a_i.interior); redundant rows map inside the hull)."""
    dual = A / (b - A @ interior)[:, None]
    return np.sort(ConvexHull(dual).vertices)


@pytest.mark.parametrize("sid", [1, 8])
def test_polytopes_bounded_nonempty_irredundant(libraries, sid):
    """Every row of the stored polytopes is a facet (Qhull, independent of remove_redundant)."""
    lib = libraries[sid]
    for i in range(0, lib.m, 5):
        Ai, bi = lib.polytope(i)
        centre, radius = chebyshev_ball(Ai, bi)
        assert centre is not None and 0 < radius < np.inf
        assert np.all(Ai @ centre < bi)
        assert len(_facets(Ai, bi, centre)) == len(Ai), i


def _with_redundant_rows(rng, dim):
    """A random polytope (around the origin) plus rows that add nothing: exact duplicates, scaled copies,
    loose parallel copies, convex combinations of two rows (touching or not), a zero row; shuffled."""
    k = 3 * dim
    A = rng.standard_normal((k, dim))
    A /= np.linalg.norm(A, axis=1)[:, None]
    A = np.vstack([A, np.eye(dim), -np.eye(dim)])
    b = np.concatenate([rng.uniform(0.5, 1.5, k), np.full(2 * dim, 1.2)])
    extra_A, extra_b = [], []
    for i in rng.choice(len(A), 3, replace=False):  # duplicates
        extra_A.append(A[i])
        extra_b.append(b[i])
    for i in rng.choice(len(A), 3, replace=False):  # scaled copies
        c = rng.uniform(0.1, 10.0)
        extra_A.append(c * A[i])
        extra_b.append(c * b[i])
    for i in rng.choice(len(A), 3, replace=False):  # loose parallel copies
        extra_A.append(A[i])
        extra_b.append(b[i] + rng.uniform(0.01, 1.0))
    for slack in (0.0, 0.0, 0.3, 1e-3):  # implied by two rows: lam a_i + (1 - lam) a_j <= ... + slack
        i, j = rng.choice(len(A), 2, replace=False)
        lam = rng.uniform(0.2, 0.8)
        extra_A.append(lam * A[i] + (1 - lam) * A[j])
        extra_b.append(lam * b[i] + (1 - lam) * b[j] + slack)
    extra_A.append(np.zeros(dim))
    extra_b.append(1.0)
    A_all = np.vstack([A, extra_A])
    b_all = np.concatenate([b, extra_b])
    order = rng.permutation(len(A_all))
    return A_all[order], b_all[order]


def _normalised_rows(A, b):
    norms = np.linalg.norm(A, axis=1)
    return {tuple(np.round(np.append(a / n, c / n), 7)) for a, c, n in zip(A, b, norms)}


@pytest.mark.parametrize("dim", [2, 3, 5])
def test_remove_redundant_keeps_exactly_the_facets(dim):
    """On inputs with redundant rows of every kind, remove_redundant returns the facets Qhull finds, each
    once, normalised; the polytope (its Qhull vertex set) is unchanged."""
    rng = np.random.default_rng(dim)
    for _ in range(10):
        A, b = _with_redundant_rows(rng, dim)
        A2, b2 = remove_redundant(A, b)
        nonzero = np.linalg.norm(A, axis=1) > 0
        ref = _facets(A[nonzero], b[nonzero], np.zeros(dim))  # the origin is inside by construction
        assert len(A2) < len(A) - 13  # at least the 14 added rows went
        assert len(A2) == len(_normalised_rows(A[nonzero][ref], b[nonzero][ref]))
        assert _normalised_rows(A2, b2) == _normalised_rows(A[nonzero][ref], b[nonzero][ref])
        np.testing.assert_allclose(np.linalg.norm(A2, axis=1), 1.0)
        V = HalfspaceIntersection(np.hstack([A[nonzero], -b[nonzero, None]]), np.zeros(dim)).intersections
        V2 = HalfspaceIntersection(np.hstack([A2, -b2[:, None]]), np.zeros(dim)).intersections
        assert _point_set(V) == _point_set(V2)


def _point_set(V):
    return {tuple(v) for v in np.round(V, 7)}


def test_remove_redundant_against_per_row_lps():
    """The LP definition, row by row with scipy: each kept row is needed (dropping it lets a_i.x exceed
    b_i), and every input row holds on the kept polytope."""
    rng = np.random.default_rng(99)
    A, b = _with_redundant_rows(rng, 4)
    # near-duplicates of two facets, apart by more than the duplicate merge's rounding (1e-12) and less
    # than the redundancy tolerance: one of each pair must stay
    A0, b0 = remove_redundant(A, b)
    near = A0[:2] + 1e-11 * rng.standard_normal((2, 4))
    A, b = np.vstack([A, near]), np.concatenate([b, b0[:2]])
    A2, b2 = remove_redundant(A, b)
    assert len(A2) == len(A0)
    for i in range(len(A2)):
        rest = np.delete(np.arange(len(A2)), i)
        res = linprog(-A2[i], A_ub=np.vstack([A2[rest], A2[i]]), b_ub=np.append(b2[rest], b2[i] + 1.0),
                      bounds=(None, None), method="highs")
        assert res.status == 0 and -res.fun > b2[i] + 1e-6, i
    for a, c in zip(A, b):
        res = linprog(-a, A_ub=A2, b_ub=b2, bounds=(None, None), method="highs")
        assert res.status == 0 and -res.fun <= c + 1e-9


def test_library_stats_dataframe(libraries):
    df = library_stats(libraries[8], samples=100_000)
    row = df.iloc[0]
    assert row.m == libraries[8].m and row.x0_covered and row.xf_covered
    assert 0 <= row.coverage_of_W_d <= 1 and row.coverage_se < 0.05
    # polytopes lie inside W_d, so they cannot fill more of the box than W_d does
    assert row.polytope_fraction_of_box <= row.W_d_fraction_of_box
    assert row.max_certificate <= row.u_max


def test_paper_polytopes_rebuild_from_their_seeds():
    """Determinism: system 8's `paper` polytope of a free-fall seed (IRIS-NP with ellipsoids, then the
    oracle's cuts or the band cut) is rebuilt bit for bit by `build_one` from the same seed index and
    random stream, and the first seeds' polytopes and the stored audit of their uncut polytopes are
    rebuilt as the committed file holds them, to `handbuilt.ITERATED` (the file was built on another
    CPU: measured, the seeds agree to 1e-15, the rows to 8e-4 and the offsets to 2.5e-3). The
    default `ellipsoid-band` library is rebuilt polytope by polytope in test_certificate."""
    from paamp_bench.decompose import DecomposeSettings, build_one, seed_omegas
    from paamp_bench.library import library_path

    lib = load_library(library_path(8, "paper"), 8)
    settings = DecomposeSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in lib.meta["settings"].items()})
    seeds, _ = seed_omegas(lib.system, settings)
    audit = lib.meta["uncut_audit"]
    checked = 0
    for i in range(5):
        kept = np.flatnonzero(np.abs(lib.seeds - seeds[i]).max(axis=1) <= handbuilt.ROUNDING)
        r = build_one((8, "paper", lib.meta["seed"], i, seeds[i], settings))
        if i == 0:
            again = build_one((8, "paper", lib.meta["seed"], i, seeds[i], settings))
            assert np.array_equal(again["A"], r["A"]) and np.array_equal(again["b"], r["b"])
        assert bool(r.get("dropped")) == (len(kept) == 0)
        if not r.get("dropped"):
            A, b = lib.polytope(int(kept[0]))
            assert r["A"].shape == A.shape
            np.testing.assert_allclose(r["A"], A, rtol=0, atol=handbuilt.ITERATED)
            np.testing.assert_allclose(r["b"], b, rtol=0, atol=handbuilt.ITERATED)
            checked += 1
        at = audit["seed_index"].index(i)
        assert r["uncut"] == pytest.approx((audit["worst_ratio"][at], audit["violating_volume"][at]),
                                           abs=handbuilt.ITERATED)
    assert checked >= 3


# ---- bad files ---------------------------------------------------------------------------------
@pytest.fixture
def copy8(tmp_path):
    dst = tmp_path / "lib8.npz"
    shutil.copy(default_library_path(8), dst)
    return dst


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}
    arrays.update(changes)
    np.savez(path, **arrays)


def test_truncated_file_refused(copy8):
    data = copy8.read_bytes()
    copy8.write_bytes(data[: len(data) // 2])
    with pytest.raises(LibraryError, match="lib8.npz"):
        load_library(copy8)


def test_tampered_arrays_refused(copy8):
    with np.load(copy8, allow_pickle=False) as d:
        b = d["b"].copy()
    b[3] += 0.5
    _rewrite(copy8, b=b)
    with pytest.raises(LibraryError, match="lib8.npz.*hash mismatch"):
        load_library(copy8)


def test_tampered_certificates_refused(copy8):
    with np.load(copy8, allow_pickle=False) as d:
        c = d["certificates"].copy()
    c[0] = 0.0
    _rewrite(copy8, certificates=c)
    with pytest.raises(LibraryError, match="hash mismatch"):
        load_library(copy8)


def test_nan_refused(copy8):
    with np.load(copy8, allow_pickle=False) as d:
        A = d["A"].copy()
    A[0, 0] = np.nan
    _rewrite(copy8, A=A)
    with pytest.raises(LibraryError, match="lib8.npz.*NaN"):
        load_library(copy8)


def test_wrong_system_refused(copy8):
    with pytest.raises(LibraryError, match="for system 8, not system 3"):
        load_library(copy8, 3)


def test_object_arrays_never_unpickled(copy8):
    _rewrite(copy8, meta=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(LibraryError, match="lib8.npz"):
        load_library(copy8)


def test_missing_and_not_a_library(tmp_path):
    with pytest.raises(LibraryError, match="not found"):
        load_library(tmp_path / "nope.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(LibraryError, match="not a polytope library"):
        load_library(tmp_path / "other.npz")


def test_meta_lies_about_system(copy8):
    with np.load(copy8, allow_pickle=False) as d:
        meta = json.loads(str(d["meta"][()]))
    meta["system"]["u_max"] = 5.0
    _rewrite(copy8, meta=np.array(json.dumps(meta)))
    with pytest.raises(LibraryError, match="differ from Table-I system 8"):
        load_library(copy8)


def test_uncut_paper_polytopes_are_unsound_and_sampling_agrees_with_the_oracle():
    """The paper's polytopes before step 4 (`decompose.uncut_audit`) break the torque limit, and
    the two audits agree: a polytope where sampling finds violating volume has an exact max |u| above
    u_max (sampling cannot find a violation the oracle misses), and the committed facts hold the audit."""
    from paamp_bench.decompose import uncut_audit
    from paamp_bench.library import library_path, read_facts

    stored = read_facts(library_path(3, "paper"))["uncut_audit"]
    worst, vol = np.array(stored["worst_ratio"]), np.array(stored["violating_volume"])
    assert stored["polytopes"] == len(worst) >= 20 and stored["unsound_polytopes"] == int(np.sum(worst > 1))
    assert stored["unsound_polytopes"] >= 1 and vol.max() > 0
    assert np.all(worst[vol > 0] > 1.0)
    # the stored audit is what the audit computes afresh (four seeds; 400 points: the oracle's part is exact)
    a = uncut_audit(get_system(3), points=400, indices=stored["seed_index"][:4])
    assert a["seed_index"] == stored["seed_index"][:4]
    assert a["worst_ratio"] == pytest.approx(stored["worst_ratio"][:4], abs=handbuilt.ITERATED)  # another CPU
    assert np.all(np.array(a["worst_ratio"])[np.array(a["violating_volume"]) > 0] > 1.0)
