"""Nested sub-libraries (the library-size family): the parent's first M polytopes with their own proof."""

import numpy as np
import pytest

from paamp_bench.errors import InputError
from paamp_bench.library import LibraryError, library_path, load_library
from paamp_bench.subsets import FAMILY_SIZES, nested_subset, subset_role


def test_a_subset_is_the_parents_first_polytopes_and_carries_a_checked_proof(libraries, tmp_path):
    parent = libraries[8]
    sub = nested_subset(parent, 40)
    assert sub.m == 40 and sub.meta["subset_of"] == parent.sha256 and sub.meta["parent_m"] == parent.m
    for i in (0, 17, 39):
        A, b = sub.polytope(i)
        Ap, bp = parent.polytope(i)
        assert np.array_equal(A, Ap) and np.array_equal(b, bp)
    # the certificate, cut to these polytopes, proves the same bound per polytope as the parent's
    bound = sub.check_soundness()
    assert np.allclose(bound, parent.check_soundness()[:40]) and np.all(bound <= parent.system.u_max + 1e-9)
    path = sub.save(tmp_path / "sub.npz")
    back = load_library(path, 8)
    assert back.sha256 == sub.sha256 and back.m == 40


def test_a_subset_whose_certificate_misses_a_polytope_is_refused(libraries, tmp_path):
    """The 30-polytope subset with the 29-polytope subset's certificate (consistent, but nothing about
    polytope 29): saving it re-checks the proof and refuses it, naming the polytope."""
    sub = nested_subset(libraries[3], 30)
    sub.certificate = nested_subset(libraries[3], 29).certificate
    with pytest.raises(LibraryError, match="polytope 29"):
        sub.save(tmp_path / "bad.npz")


@pytest.mark.parametrize("size", [0, 10_000, 2.5, True])
def test_bad_sizes_are_input_errors(libraries, size):
    with pytest.raises(InputError, match="size"):
        nested_subset(libraries[3], size)


def test_the_committed_family_is_nested_and_matches_its_parent(libraries):
    for sid in (3, 8):
        parent = libraries[sid]
        previous = None
        for size in FAMILY_SIZES:
            sub = load_library(library_path(sid, subset_role(size)), sid)
            assert sub.m == size and sub.meta["subset_of"] == parent.sha256
            assert np.array_equal(sub.A, parent.A[: sub.row_start[-1]])
            if previous is not None:
                assert np.array_equal(previous.A, sub.A[: previous.row_start[-1]])
            previous = sub


def test_any_selection_keeps_each_polytope_with_its_own_proof(libraries, tmp_path):
    """Polytopes 3, 10, 11 and 57 of a parent, in order: each equals the parent's, the renumbered
    certificate proves each by the parent's bound, and the file saves and loads (its proof re-checked)."""
    from paamp_bench.subsets import select_polytopes

    parent = libraries[5]
    keep = np.array([3, 10, 11, 57])
    sub = select_polytopes(parent, keep)
    for new, old in enumerate(keep):
        assert all(np.array_equal(x, y) for x, y in zip(sub.polytope(new), parent.polytope(old)))
    assert np.allclose(sub.check_soundness(), parent.check_soundness()[keep])
    assert load_library(sub.save(tmp_path / "pick.npz"), 5).m == 4
    with pytest.raises(InputError, match="increasing"):
        select_polytopes(parent, np.array([10, 3]))


def test_a_build_drops_the_polytopes_its_certificate_does_not_prove():
    """With u_max lowered between two polytopes' certified bounds, exactly the polytopes whose bound
    exceeds it are dropped (and named with their bounds); the rest keep their proof under the new limit.
    (The `paper` library: its polytopes' bounds spread below u_max; a band library's all touch it.)"""
    from dataclasses import replace

    from paamp_bench.decompose import drop_uncertified

    parent = nested_subset(load_library(library_path(4, "paper"), 4), 40)
    bound = parent.check_soundness()
    limit = float(np.sort(bound)[30])  # ten polytopes above it (ties aside)
    strict = replace(parent, system=replace(parent.system, u_max=limit), proven_bounds=None)
    kept = drop_uncertified(strict)
    dropped = np.flatnonzero(bound > limit + 1e-9)
    assert kept.meta["uncertified_dropped"]["polytopes"] == dropped.tolist() and len(dropped) >= 5
    assert np.allclose(kept.meta["uncertified_dropped"]["bounds"], bound[dropped])
    assert kept.m == parent.m - len(dropped) and np.all(kept.check_soundness() <= limit + 1e-9)
    assert drop_uncertified(parent) is parent  # nothing to drop at the real u_max
