"""The cached element pattern: assemblies through it equal the COO sums, entry for entry."""
import numpy as np
import pytest
import scipy.sparse as sp

from cfd.fem import assembly as asm
from cfd.fem.manufactured import box_mesh
from cfd.fem.space import P2P1Space
from cfd.fem.sparsity import ElementPattern


@pytest.fixture(scope="module")
def space():
    pts, tets = box_mesh((3, 2, 2), (3.0, 2.0, 2.0))
    rng = np.random.default_rng(4)
    return P2P1Space(pts + rng.uniform(-0.05, 0.05, pts.shape), tets)


def _coo(local, dofs, n):
    m, a, _ = local.shape
    rows = np.repeat(dofs, a, axis=1).ravel()
    cols = np.tile(dofs, (1, a)).ravel()
    return sp.coo_matrix((local.ravel(), (rows, cols)), shape=(n, n)).tocsr()


def test_scalar_assembly_equals_the_coo_sum(space):
    rng = np.random.default_rng(0)
    local = rng.normal(size=(space.n_tets, 10, 10))
    mat = space.p2_pattern.assemble(local)
    ref = _coo(local, space.tet_p2, space.n_p2)
    mat.check_format(full_check=True)
    assert mat.nnz == ref.nnz and abs(mat - ref).max() < 1e-13
    # the pattern holds exactly the pairs of dofs that share an element
    assert np.array_equal(mat.indptr, ref.indptr) and np.array_equal(mat.indices, ref.indices)


def test_blocked_assembly_places_each_scalar_block(space):
    rng = np.random.default_rng(1)
    local = rng.normal(size=(space.n_tets, 3, 3, 10, 10))
    mat = space.p2_pattern.assemble_blocks(local)
    mat.check_format(full_check=True)
    ref = sp.bmat([[_coo(local[:, p, q], space.tet_p2, space.n_p2) for q in range(3)] for p in range(3)],
                  format="csr")
    assert abs(mat - ref).max() < 1e-13
    n = space.n_p2
    assert abs(mat[n:2 * n, 2 * n:] - _coo(local[:, 1, 2], space.tet_p2, n)).max() < 1e-13


def test_matrices_built_on_the_pattern_are_independent(space):
    a = space.p2_pattern.assemble(np.ones((space.n_tets, 10, 10)))
    b = space.p2_pattern.assemble(np.ones((space.n_tets, 10, 10)))
    a.data[:] = 0.0
    a.indices[:] = 0                      # an in-place change of one matrix leaves the next alone
    assert b.sum() == pytest.approx(100.0 * space.n_tets) and b.indices.max() > 0


def test_newton_matrix_is_the_derivative_of_the_convection(space):
    """N(w) v = C(v) w: the Newton term (v . grad) w is the convection of w by v."""
    rng = np.random.default_rng(2)
    w, v = rng.normal(size=(space.n_p2, 3)), rng.normal(size=(space.n_p2, 3))
    nm = asm.newton_matrix(space, w, 3.0)
    cv = asm.convection_matrix(space, v, 3.0)
    lhs = nm @ v.T.ravel()
    rhs = np.concatenate([cv @ w[:, a] for a in range(3)])
    assert np.abs(lhs - rhs).max() < 1e-12 * np.abs(rhs).max()


def test_a_local_array_of_the_wrong_shape_is_refused(space):
    with pytest.raises(ValueError, match="do not fit"):
        space.p2_pattern.assemble(np.zeros((space.n_tets, 4, 4)))
    assert ElementPattern(space.tets, space.n_vertices).nnz > space.n_vertices
