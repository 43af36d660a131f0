"""The warm start's host-side shortcuts equal what they replace, bit for bit: the direct CSC
build (scipy.sparse.csc_matrix) and the cached constraint forms (the uncached computation)."""

import numpy as np
import scipy.sparse as sp

from jaxcal._conic import dense_to_csc
from jaxcal.stability import constraints as C
from jaxcal.stability import radial_family
from jaxcal.stability.system import _form


def _same(a, b):
    return a.shape == b.shape and np.array_equal(a, b) and np.array_equal(np.signbit(a),
                                                                          np.signbit(b))


def test_dense_to_csc_equals_scipy():
    rng = np.random.default_rng(4)
    for _ in range(200):
        M = rng.normal(size=(rng.integers(1, 30), rng.integers(1, 30)))
        M[rng.random(M.shape) < rng.random()] = 0.0
        a, b = dense_to_csc(M), sp.csc_matrix(M)
        assert a.shape == b.shape
        for name in ("data", "indices", "indptr"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and np.array_equal(x, y)


def test_cached_forms_equal_uncached():
    fam = radial_family("opencv8")
    rng = np.random.default_rng(5)
    k = rng.normal(size=fam.n_radial) * 0.1
    num = np.arange(fam.n_radial) < fam.n
    for name in ("no_pole", "barrel", "injective", "decreasing"):
        for lin, kf, free in ((k, k, num), (None, k, num), (None, k, np.zeros_like(num))):
            ref = (C.linearized_form(name, fam, lin) if lin is not None
                   else C.affine_form(name, fam, kf, free))
            for _ in range(2):  # the miss, then the hit
                got = _form(name, fam, lin, kf, free)
                for g, r in zip(got, ref, strict=True):
                    assert _same(g, r) and not g.flags.writeable
