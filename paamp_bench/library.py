"""The polytope library: the one artifact every formulation is compiled from.

File format (docs/formats.md, section Library file format), one `.npz` per library, read with
`numpy.load(path, allow_pickle=False)`:

- `A` float64 (total_rows, n), `b` float64 (total_rows,): all polytopes' rows;
- `row_start` int64 (m + 1,): polytope i is rows row_start[i]:row_start[i+1];
- `meta`: 0-d unicode JSON: format version, system parameters, method and
  settings, seed, package version, build time, `sha256` of A, b, row_start and
  `extras_sha256` of the optional arrays;
- the certificate (`certificate.py`): `cert_poly`, `cert_time`, `cert_normal`, `cert_offset`
  (one entry per certificate line), `cert_y_line`, `cert_y_row`, `cert_y_val` (its multipliers),
  hashed as `certificate_sha256`;
- optional: `seeds` (m, n), `centres` (m, n), `radii` (m,) Chebyshev balls,
  `certificates` (m,) the bound on max_k |u(t_k)| each polytope claims,
  `band_slopes` (m, d) the chord-band slopes of a band polytope (`certify`).

Loading checks the hashes, shapes, finiteness and that the file is for the
system asked, then re-checks the certificate: every polytope is proved inside W_d at its
certified times, by matrix products, with no LP. Each failure is a LibraryError naming the file.

Beside each library, `<name>.facts.json` holds the facts computed once at decompose
time (statistics, the X_0/X_f polygons) for the report, tied to the library's sha256.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from . import __version__
from .certificate import CERT_ARRAYS, Certificate, CertificateError, check_certificate
from .errors import InputError, LibraryError
from .fsutil import atomic_write
from .systems import System, get_system

FORMAT_VERSION = 2
REQUIRED = ("A", "b", "row_start", "meta")
EXTRAS = ("seeds", "centres", "radii", "certificates", "band_slopes")
LIBRARY_DIR = Path(__file__).resolve().parent.parent / "results" / "libraries"


def default_library_path(system_id: int) -> Path:
    return LIBRARY_DIR / f"system-{system_id}.npz"


def library_path(system_id: int, role: str = "default") -> Path:
    """The committed library of a role: `default` is system-K.npz, any other is system-K-<role>.npz."""
    if not isinstance(role, str) or not re.fullmatch(r"[a-z0-9][a-z0-9-]*", role):
        raise InputError(f"library role {role!r}: use lower-case letters, digits and dashes (e.g. certified-band)")
    return default_library_path(system_id) if role == "default" else LIBRARY_DIR / f"system-{system_id}-{role}.npz"


def library_sha256(path: str | os.PathLike) -> str:
    """The content hash a library file declares (checked in full by load_library)."""
    path = Path(path)
    if not path.is_file():
        raise LibraryError(f"{path}: library file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            return str(json.loads(str(data["meta"][()]))["sha256"])
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise LibraryError(f"{path}: unreadable library file ({type(exc).__name__}: {exc})") from None


def facts_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.stem + ".facts.json")


def read_facts(path: str | os.PathLike) -> dict | None:
    """The stored facts of a library file, or None when missing or not of this library's content."""
    try:
        facts = json.loads(facts_path(path).read_text())
        return facts if facts.get("sha256") == library_sha256(path) else None
    except (OSError, ValueError, LibraryError):
        return None


def write_facts(library: "PolytopeLibrary", facts: dict) -> Path:
    out = facts_path(library.path)
    atomic_write(out, json.dumps(dict(facts, sha256=library.sha256), sort_keys=True) + "\n")
    return out


_CHECKED: dict[str, np.ndarray] = {}  # certificates already checked in this process, by content hash


def _sha256(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


@dataclass
class PolytopeLibrary:
    """m polytopes S_i = {omega : A_i omega <= b_i} of one system, stacked row-wise."""

    system: System
    A: np.ndarray
    b: np.ndarray
    row_start: np.ndarray
    meta: dict = field(default_factory=dict)
    seeds: np.ndarray | None = None
    centres: np.ndarray | None = None
    radii: np.ndarray | None = None
    certificates: np.ndarray | None = None
    band_slopes: np.ndarray | None = None
    path: Path | None = None
    certificate: Certificate | None = None
    proven_bounds: np.ndarray | None = None  # (m,) what the certificate proves; set by check_soundness

    @property
    def m(self) -> int:
        return len(self.row_start) - 1

    @property
    def n(self) -> int:
        return self.A.shape[1]

    def polytope(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(A_i, b_i) of polytope i."""
        s, e = self.row_start[i], self.row_start[i + 1]
        return self.A[s:e], self.b[s:e]

    def polytopes(self):
        for i in range(self.m):
            yield self.polytope(i)

    @property
    def rows_per_polytope(self) -> np.ndarray:
        return np.diff(self.row_start)

    @cached_property
    def sha256(self) -> str:
        return _sha256(self.A, self.b, self.row_start)

    @cached_property
    def owner(self) -> np.ndarray:
        """owner[r] = index of the polytope that row r belongs to."""
        return np.repeat(np.arange(self.m), self.rows_per_polytope)

    def contains(self, omega: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Boolean (k, m): omega_k in S_i, for omegas of shape (k, n); vectorised over all rows."""
        omega = np.atleast_2d(np.asarray(omega, dtype=float))
        slack = omega @ self.A.T - self.b  # (k, rows)
        bad = slack > tol
        # a polytope contains omega iff none of its rows is violated
        viol = np.add.reduceat(bad.astype(np.int32), self.row_start[:-1], axis=1)
        return viol == 0

    def check_soundness(self) -> np.ndarray:
        """Re-check the stored certificate (matrix products and 2-D geometry, no LP; `certificate.py`):
        the proven bound on max |u| over each polytope at its certified times, which must be <= u_max
        (to 1e-9 Nm) and <= the `certificates` it claims. Raises LibraryError otherwise."""
        name = str(self.path or "library")
        if self.certificate is None:
            raise LibraryError(f"{name}: no soundness certificate (python -m paamp_bench certify writes one)")
        key = self.sha256 + _sha256(*self.certificate.arrays().values())
        bound = _CHECKED.get(key)
        if bound is None:
            try:
                bound = check_certificate(self.certificate, self.system, self.A, self.b, self.row_start)
            except CertificateError as exc:
                raise LibraryError(f"{name}: certificate refused: {exc}") from None
            _CHECKED[key] = bound
        if np.any(bound > self.system.u_max + 1e-9):
            i = int(np.argmax(bound))
            raise LibraryError(f"{name}: polytope {i} is not proved inside W_d: its certificate bounds |u| by "
                               f"{bound[i]:.9g} > u_max = {self.system.u_max}")
        if self.certificates is not None and np.any(self.certificates < bound - 1e-9):
            i = int(np.argmax(bound - self.certificates))
            raise LibraryError(f"{name}: polytope {i} claims |u| <= {self.certificates[i]:.9g}, but its certificate "
                               f"proves only {bound[i]:.9g}")
        self.proven_bounds = bound
        return bound

    def _extras(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in EXTRAS if getattr(self, k) is not None}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the .npz atomically (temp file + rename), with hashes in meta."""
        path = Path(path)
        extras = self._extras()
        if self.certificate is None:
            raise LibraryError(f"{path}: a library is saved with its certificate (certify.library_certificate)")
        self.certificates = None  # what a saved library claims is what its certificate proves
        self.certificates = self.check_soundness()
        extras = self._extras()
        cert = self.certificate.arrays()
        meta = dict(self.meta)
        meta.update(
            format_version=FORMAT_VERSION,
            system=self.system.to_json(),
            package_version=__version__,
            m=self.m,
            sha256=self.sha256,
            extras_sha256=_sha256(*[extras[k] for k in sorted(extras)]),
            extras=sorted(extras),
            certificate_sha256=_sha256(*[cert[k] for k in CERT_ARRAYS]),
        )
        atomic_write(path, lambda f: np.savez_compressed(f, A=self.A, b=self.b, row_start=self.row_start,
                                                         meta=np.array(json.dumps(meta, sort_keys=True)),
                                                         **extras, **cert))
        self.meta = meta
        self.path = path
        return path


def load_library(path: str | os.PathLike, system: System | int | None = None, verify: bool = True) -> PolytopeLibrary:
    """Load and check a library file; `system` (if given) must match the file's.

    verify=False skips the certificate (and accepts a format-1 file, which has none): only for
    `python -m paamp_bench certify`, which derives one."""
    path = Path(path)
    name = str(path)
    if not path.is_file():
        raise LibraryError(f"{name}: library file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in REQUIRED if k not in data.files]
            if missing:
                raise LibraryError(f"{name}: not a polytope library (missing arrays {missing})")
            arrays = {k: data[k] for k in data.files}
    except LibraryError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise LibraryError(f"{name}: unreadable or truncated library file ({type(exc).__name__}: {exc})") from None
    try:
        meta = json.loads(str(arrays["meta"][()]))
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise LibraryError(f"{name}: meta is not valid JSON ({exc})") from None
    A, b, row_start = arrays["A"], arrays["b"], arrays["row_start"]
    if meta.get("format_version") != FORMAT_VERSION and (verify or meta.get("format_version") != 1):
        raise LibraryError(f"{name}: format version {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    if A.dtype != np.float64 or b.dtype != np.float64 or row_start.dtype != np.int64:
        raise LibraryError(f"{name}: arrays have the wrong dtypes (A, b float64; row_start int64)")
    if A.ndim != 2 or b.ndim != 1 or row_start.ndim != 1 or len(b) != len(A) or len(row_start) < 2:
        raise LibraryError(f"{name}: arrays have inconsistent shapes")
    if row_start[0] != 0 or row_start[-1] != len(A) or np.any(np.diff(row_start) <= 0):
        raise LibraryError(f"{name}: row_start does not partition the rows of A")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise LibraryError(f"{name}: A or b contains NaN or inf")
    if _sha256(A, b, row_start) != meta.get("sha256"):
        raise LibraryError(f"{name}: hash mismatch: the arrays do not match the sha256 in meta (tampered or damaged)")
    extras = {k: arrays[k] for k in EXTRAS if k in arrays}
    if sorted(extras) != meta.get("extras", []) or \
            _sha256(*[extras[k] for k in sorted(extras)]) != meta.get("extras_sha256"):
        raise LibraryError(f"{name}: hash mismatch in the extra arrays (seeds, certificates, ...)")
    for k, v in extras.items():
        if not np.all(np.isfinite(v)):
            raise LibraryError(f"{name}: array {k} contains NaN or inf")
    cert = {k: arrays[k] for k in CERT_ARRAYS if k in arrays}
    if not verify and len(cert) < len(CERT_ARRAYS):
        cert = None
    elif len(cert) < len(CERT_ARRAYS):
        raise LibraryError(f"{name}: no soundness certificate (missing arrays "
                           f"{[k for k in CERT_ARRAYS if k not in cert]}; python -m paamp_bench certify writes one)")
    elif _sha256(*[cert[k] for k in CERT_ARRAYS]) != meta.get("certificate_sha256"):
        raise LibraryError(f"{name}: hash mismatch in the certificate arrays (tampered or damaged)")
    if cert is not None and (any(cert[k].dtype != np.int64 for k in ("cert_poly", "cert_y_line", "cert_y_row"))
                             or not all(np.all(np.isfinite(v)) for v in cert.values())):
        raise LibraryError(f"{name}: certificate arrays have the wrong dtypes or are not finite")
    sysmeta = meta.get("system", {})
    try:
        file_system = get_system(sysmeta.get("id"))
    except Exception:
        raise LibraryError(f"{name}: meta names no known system") from None
    if (file_system.n, file_system.T, file_system.u_max, file_system.d) != \
            (sysmeta.get("n"), sysmeta.get("T"), sysmeta.get("u_max"), sysmeta.get("n_samples")):
        raise LibraryError(f"{name}: system parameters in meta differ from Table-I system {file_system.id}")
    if A.shape[1] != file_system.n:
        raise LibraryError(f"{name}: A has {A.shape[1]} columns, system {file_system.id} has n = {file_system.n}")
    if system is not None:
        want = system if isinstance(system, System) else get_system(system)
        if want.id != file_system.id:
            raise LibraryError(f"{name}: library is for system {file_system.id}, not system {want.id}")
        file_system = want
    library = PolytopeLibrary(file_system, A, b, row_start, meta, path=path,
                              certificate=Certificate.from_arrays(cert) if cert else None, **extras)
    if verify:
        library.check_soundness()
    return library


def reaches(library: PolytopeLibrary, x: np.ndarray, at_end: bool) -> np.ndarray:
    """Polytopes j with x in X_0(S_j) (at_end False) or X_f(S_j) (at_end True): one LP each."""
    from .lp import PolytopeLP

    seg = library.system.segment
    H = seg.HT if at_end else seg.H0
    x = np.asarray(x, dtype=float)
    hits = []
    for j, (Aj, bj) in enumerate(library.polytopes()):
        # H omega = x as two pairs of inequalities, then any feasible point will do
        lp = PolytopeLP(np.vstack([Aj, H, -H]), np.concatenate([bj, x + 1e-9, -x + 1e-9]))
        status, _, _ = lp.maximise(np.zeros(library.n))
        if status == "optimal":
            hits.append(j)
    return np.array(hits, dtype=int)


def library_stats(library: PolytopeLibrary, samples: int = 200_000, seed: int = 0,
                  x0=(0.0, 0.0), xf=(np.pi, 0.0)):
    """One-row pandas DataFrame of library statistics (issue 3).

    Coverage: the fraction of W_d (inside the domain box) that the union of
    polytopes covers, estimated from `samples` uniform box points, with its
    binomial standard error over the feasible samples.
    """
    import pandas as pd

    system = library.system
    rng = np.random.default_rng(seed)
    pts = system.box_lower + (system.box_upper - system.box_lower) * rng.random((samples, system.n))
    feasible = system.feasible(pts)
    covered = np.zeros(samples, dtype=bool)
    # only W_d points can be covered (polytopes lie inside W_d), so test just those
    idx = np.flatnonzero(feasible)
    for start in range(0, len(idx), 2000):
        chunk = idx[start:start + 2000]
        covered[chunk] = library.contains(pts[chunk]).any(axis=1)
    nf = int(feasible.sum())
    p = float(covered[feasible].mean()) if nf else 0.0
    se = float(np.sqrt(p * (1 - p) / nf)) if nf else float("nan")
    rows = library.rows_per_polytope
    radii = library.radii if library.radii is not None else np.full(library.m, np.nan)
    starts = reaches(library, x0, at_end=False)
    goals = reaches(library, xf, at_end=True)
    return pd.DataFrame([{
        "system": system.id,
        "method": library.meta.get("method"),
        "m": library.m,
        "rows_min": int(rows.min()), "rows_median": float(np.median(rows)), "rows_max": int(rows.max()),
        "cheb_radius_min": float(radii.min()), "cheb_radius_median": float(np.median(radii)),
        "cheb_radius_max": float(radii.max()),
        "W_d_fraction_of_box": nf / samples,
        "coverage_of_W_d": p, "coverage_se": se,
        "polytope_fraction_of_box": float(covered.mean()),
        "x0_polytopes": int(len(starts)), "xf_polytopes": int(len(goals)),
        "x0_covered": bool(len(starts)), "xf_covered": bool(len(goals)),
        "max_certificate": float(library.certificates.max()) if library.certificates is not None else float("nan"),
        "u_max": system.u_max,
        "build_seconds": library.meta.get("build_seconds"),
        "sha256": library.sha256[:16],
    }])


def sample_polytope(A: np.ndarray, b: np.ndarray, count: int, rng: np.random.Generator,
                    start: np.ndarray, chains: int = 50, burn: int = 20) -> np.ndarray:
    """`count` points inside {A x <= b} by hit-and-run (random direction, uniform on the chord).

    `chains` chains start at the interior point `start` and are thinned
    evenly; points fill the interior, not only the vertices.
    """
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    x = np.repeat(np.asarray(start, float)[None, :], chains, axis=0)
    steps = burn + int(np.ceil(count / chains))
    out = []
    for step in range(steps):
        d = rng.standard_normal(x.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        Ad = d @ A.T  # (chains, rows)
        slack = b - x @ A.T  # >= 0
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = slack / Ad
        t_hi = np.where(Ad > 1e-14, ratio, np.inf).min(axis=1)
        t_lo = np.where(Ad < -1e-14, ratio, -np.inf).max(axis=1)
        t = t_lo + (t_hi - t_lo) * rng.random(chains)
        x = x + t[:, None] * d
        if step >= burn:
            out.append(x.copy())
    return np.vstack(out)[:count]
