"""Vectorised assembly of the Taylor-Hood P2-P1 forms into scipy.sparse matrices.

Every element matrix is computed for all M elements at once and scattered with one
COO -> CSR conversion (duplicates summed). Because the elements are affine, each form is a
reference tensor (integrals over the reference tetrahedron of products of basis functions and
their barycentric derivatives, computed once with a quadrature rule exact for its degree)
contracted with per-element geometric factors (volume, barycentric gradients): the element
loop becomes a dense (M, k) @ (k, 100) product. All integrals are therefore exact.

Velocity unknowns are *blocked*: the vector field u (n_p2, 3) is the vector
[u_x (n_p2), u_y (n_p2), u_z (n_p2)], so vector operators are 3 x 3 block matrices of
scalar P2 matrices. Units: whatever the mesh and coefficients carry (SI in the solver).

Forms (u, v velocity; p, q pressure; phi P2, psi P1 basis):
  stiffness_p2        K_ij  = int grad phi_i . grad phi_j
  viscous_matrix      laplace:   mu int grad u : grad v           (natural BC mu du/dn - p n = 0)
                      symmetric: 2 mu int eps(u) : eps(v)         (natural BC (2 mu eps(u) - p I) n = 0)
  divergence_matrix   B_kj  = -int psi_k div phi_j                (N, 3 n_p2)
  pressure_mass       Mp_kl = int psi_k psi_l
  mass_p2             M_ij  = int phi_i phi_j
  convection_matrix   C_ij  = rho int phi_i (w . grad phi_j)      (Oseen, scalar: the same per component)
  newton_matrix       W     = rho int ((u . grad) w) . v          (3 x 3 blocks)
  stiffness_p1        Ap_kl = int grad psi_k . grad psi_l         (pressure Laplacian, PCD)
  convection_p1       Np_kl = rho int psi_k (w . grad psi_l)      (pressure convection, PCD)
  inflow_robin_p1     R_kl  = -rho int_{w.n<0} (w . n) psi_k psi_l (PCD inflow Robin term)
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from .elements import p2_basis, p2_grad_bary, p2_triangle_basis
from .quadrature import tet_rule, triangle_rule
from .space import P2P1Space

VISCOUS_FORMS = ("laplace", "symmetric")


# ---------------------------------------------------------------- reference tensors
@lru_cache(maxsize=None)
def _ref_grad_grad() -> np.ndarray:
    """R[i, j, l, k] = int_ref dphi_i/dlam_l dphi_j/dlam_k / |T|, (10, 10, 4, 4)."""
    bary, w = tet_rule(2)
    g = p2_grad_bary(bary)
    return np.einsum("q,qil,qjk->ijlk", w, g, g)


@lru_cache(maxsize=None)
def _ref_p1_grad() -> np.ndarray:
    """T[k, j, l] = int_ref lam_k dphi_j/dlam_l / |T|, (4, 10, 4)."""
    bary, w = tet_rule(2)
    return np.einsum("q,qk,qjl->kjl", w, bary, p2_grad_bary(bary))


@lru_cache(maxsize=None)
def _ref_mass(kind: str) -> np.ndarray:
    bary, w = tet_rule(4 if kind == "p2" else 2)
    phi = p2_basis(bary) if kind == "p2" else bary
    return np.einsum("q,qi,qj->ij", w, phi, phi)


@lru_cache(maxsize=None)
def _ref_p1_p2() -> np.ndarray:
    """T[k, j] = int_ref lam_k phi_j / |T|, (4, 10) (degree 3)."""
    bary, w = tet_rule(3)
    return np.einsum("q,qk,qj->kj", w, bary, p2_basis(bary))


@lru_cache(maxsize=None)
def _ref_phi_phi_dphi() -> np.ndarray:
    """T[i, j, k, l] = int_ref phi_i phi_j dphi_k/dlam_l / |T|, (10, 10, 10, 4) (degree 5)."""
    bary, w = tet_rule(5)
    phi, g = p2_basis(bary), p2_grad_bary(bary)
    return np.einsum("q,qi,qj,qkl->ijkl", w, phi, phi, g)


# ---------------------------------------------------------------- scatter helpers
def _index_dtype(n: int):
    return np.int32 if n < 2 ** 31 - 1 else np.int64


def scatter(local: np.ndarray, row_dofs: np.ndarray, col_dofs: np.ndarray,
            shape: tuple[int, int]) -> sp.csr_matrix:
    """Sum element matrices local (M, a, b) at (row_dofs (M, a), col_dofs (M, b)) into CSR."""
    it = _index_dtype(max(shape))
    m, a, b = local.shape
    rows = np.broadcast_to(row_dofs.astype(it)[:, :, None], (m, a, b)).ravel()
    cols = np.broadcast_to(col_dofs.astype(it)[:, None, :], (m, a, b)).ravel()
    mat = sp.coo_matrix((local.ravel(), (rows, cols)), shape=shape).tocsr()
    mat.sum_duplicates()
    return mat


def block3(blocks: list[list[sp.spmatrix | None]]) -> sp.csr_matrix:
    """3 x 3 block matrix in CSR from scalar blocks (None = zero)."""
    return sp.bmat(blocks, format="csr")


# ---------------------------------------------------------------- forms
def stiffness_p2(space: P2P1Space) -> sp.csr_matrix:
    """(n_p2, n_p2) scalar stiffness int grad phi_i . grad phi_j (SPD up to constants)."""
    gl = space.grad_lambda
    geo = np.einsum("mlx,mkx->mlk", gl, gl) * space.volumes[:, None, None]     # (M, 4, 4)
    ref = _ref_grad_grad().transpose(2, 3, 0, 1).reshape(16, 100)
    local = (geo.reshape(-1, 16) @ ref).reshape(-1, 10, 10)
    return scatter(local, space.tet_p2, space.tet_p2, (space.n_p2, space.n_p2))


def gradient_cross_blocks(space: P2P1Space) -> list[list[sp.csr_matrix]]:
    """G[a][b]_ij = int d phi_i/dx_b  d phi_j/dx_a, the 3 x 3 scalar blocks of int grad u^T : grad v."""
    gl, vol = space.grad_lambda, space.volumes
    ref = _ref_grad_grad().transpose(2, 3, 0, 1).reshape(16, 100)
    out = [[None] * 3 for _ in range(3)]
    for a in range(3):
        for b in range(3):
            geo = np.einsum("ml,mk->mlk", gl[:, :, b], gl[:, :, a]) * vol[:, None, None]
            local = (geo.reshape(-1, 16) @ ref).reshape(-1, 10, 10)
            out[a][b] = scatter(local, space.tet_p2, space.tet_p2, (space.n_p2, space.n_p2))
    return out


def viscous_matrix(space: P2P1Space, mu: float, viscous_form: str = "laplace",
                   stiffness: sp.csr_matrix | None = None) -> sp.csr_matrix:
    """(3 n_p2, 3 n_p2) viscous operator, blocked; see the module docstring for the two forms."""
    if viscous_form not in VISCOUS_FORMS:
        raise ValueError(f"viscous_form must be one of {VISCOUS_FORMS}, got {viscous_form!r}")
    k = stiffness_p2(space) if stiffness is None else stiffness
    if viscous_form == "laplace":
        return mu * sp.block_diag([k, k, k], format="csr")
    cross = gradient_cross_blocks(space)
    return block3([[mu * ((k if a == b else 0) + cross[a][b]) for b in range(3)] for a in range(3)])


def divergence_matrix(space: P2P1Space) -> sp.csr_matrix:
    """(N, 3 n_p2) B with B[k, a*n_p2 + j] = -int psi_k d phi_j / dx_a."""
    ref = _ref_p1_grad()                                               # (4, 10, 4) [k, j, l]
    geo = space.grad_lambda * space.volumes[:, None, None]             # (M, 4, 3) [l, a]
    local = -np.einsum("mla,kjl->makj", geo, ref, optimize=True)       # (M, 3, 4, 10)
    n2 = space.n_p2
    cols = space.tet_p2[:, None, :] + (np.arange(3) * n2)[None, :, None]   # (M, 3, 10)
    return scatter(local.transpose(0, 2, 1, 3).reshape(-1, 4, 30), space.tets,
                   cols.reshape(-1, 30), (space.n_vertices, 3 * n2))


def pressure_mass(space: P2P1Space) -> sp.csr_matrix:
    """(N, N) P1 mass matrix int psi_k psi_l (m^3)."""
    local = space.volumes[:, None, None] * _ref_mass("p1")[None]
    return scatter(local, space.tets, space.tets, (space.n_vertices, space.n_vertices))


def mass_p2(space: P2P1Space) -> sp.csr_matrix:
    """(n_p2, n_p2) scalar P2 mass matrix int phi_i phi_j (m^3)."""
    local = space.volumes[:, None, None] * _ref_mass("p2")[None]
    return scatter(local, space.tet_p2, space.tet_p2, (space.n_p2, space.n_p2))


def convection_matrix(space: P2P1Space, w: np.ndarray, rho: float) -> sp.csr_matrix:
    """(n_p2, n_p2) scalar Oseen operator rho int phi_i (w . grad phi_j) for the P2 field w (n_p2, 3).

    The vector convection operator is block_diag(C, C, C).
    """
    wl = w[space.tet_p2]                                               # (M, 10, 3)
    coef = np.einsum("mkx,mlx->mkl", wl, space.grad_lambda) * (rho * space.volumes)[:, None, None]
    # C_ij = sum_kl (w_k . grad lam_l) int phi_i phi_k dphi_j/dlam_l: reference T[i, k, j, l]
    ref = _ref_phi_phi_dphi().transpose(1, 3, 0, 2).reshape(40, 100)   # [k, l] x [i, j]
    local = (coef.reshape(-1, 40) @ ref).reshape(-1, 10, 10)
    return space.p2_pattern.assemble(local)


def newton_matrix(space: P2P1Space, w: np.ndarray, rho: float) -> sp.csr_matrix:
    """(3 n_p2, 3 n_p2) Newton term: block (a, b)_ij = rho int phi_i phi_j d w_a / dx_b."""
    wl = w[space.tet_p2]                                               # (M, 10, 3)
    ref = _ref_phi_phi_dphi().transpose(2, 3, 0, 1).reshape(40, 100)
    # coef[m, a, b, k, l] = w_{k,a} d lam_l / dx_b (rho |T|): one (M*9, 40) @ (40, 100) product
    coef = np.einsum("mka,mlb->mabkl", wl, space.grad_lambda) * (rho * space.volumes)[:, None, None, None, None]
    local = (coef.reshape(-1, 40) @ ref).reshape(-1, 3, 3, 10, 10)
    return space.p2_pattern.assemble_blocks(local)


def streamline_diffusion_p2(space: P2P1Space, w: np.ndarray, mu: float, rho: float) -> sp.csr_matrix:
    """(n_p2, n_p2) streamline-diffusion term int tau rho (w_T . grad phi_i)(w_T . grad phi_j)
    with the element-mean velocity w_T of the P2 field w (n_p2, 3) and
    tau = h / (2 |w_T|) (1 - 1 / Pe_T) where the element Peclet number Pe_T = rho |w_T| h / (2 mu)
    exceeds 1 (zero elsewhere) (Elman, Silvester and Wathen 2014, 8.3), with h = h_T / 2, half the
    longest edge: the node spacing of a quadratic element. The full h_T adds twice the diffusion the
    P2 block needs, and the AMG built on it preconditions the Oseen / Newton block worse
    (benchmarks/results_solve.md, "Streamline diffusion at the P2 node spacing").
    Used only inside preconditioners (the AMG hierarchy of the convection-diffusion block),
    never in the discrete equations."""
    wt = w[space.tet_p2].mean(axis=1)                                  # (M, 3)
    pts = space.points[space.tets]
    edges = pts[:, [0, 0, 0, 1, 1, 2]] - pts[:, [1, 2, 3, 2, 3, 3]]
    h = 0.5 * np.linalg.norm(edges, axis=2).max(axis=1)
    speed = np.linalg.norm(wt, axis=1)
    pe = rho * speed * h / (2.0 * mu)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(pe > 1.0, h / (2.0 * np.maximum(speed, 1e-300)) * (1.0 - 1.0 / pe), 0.0)
    wg = np.einsum("mx,mlx->ml", wt, space.grad_lambda)                # w_T . grad lam_l
    geo = np.einsum("ml,mk->mlk", wg, wg) * (rho * tau * space.volumes)[:, None, None]
    ref = _ref_grad_grad().transpose(2, 3, 0, 1).reshape(16, 100)
    local = (geo.reshape(-1, 16) @ ref).reshape(-1, 10, 10)
    return space.p2_pattern.assemble(local)


def stiffness_p1(space: P2P1Space) -> sp.csr_matrix:
    """(N, N) P1 stiffness int grad psi_k . grad psi_l (m), the pressure Laplacian of PCD."""
    gl = space.grad_lambda
    local = np.einsum("mkx,mlx->mkl", gl, gl) * space.volumes[:, None, None]
    return scatter(local, space.tets, space.tets, (space.n_vertices, space.n_vertices))


def convection_p1(space: P2P1Space, w: np.ndarray, rho: float) -> sp.csr_matrix:
    """(N, N) P1 convection rho int psi_k (w . grad psi_l) for the P2 velocity w (n_p2, 3) (exact)."""
    wl = w[space.tet_p2]                                               # (M, 10, 3)
    wg = np.einsum("mjx,mlx->mjl", wl, space.grad_lambda)              # w_j . grad lam_l
    local = np.einsum("kj,mjl->mkl", _ref_p1_p2(), wg) * (rho * space.volumes)[:, None, None]
    return scatter(local, space.tets, space.tets, (space.n_vertices, space.n_vertices))


def _outward_area_vectors(space: P2P1Space, tri: np.ndarray) -> np.ndarray:
    """(K, 3) twice the area times the outward unit normal of boundary triangles (K, 3), the
    outward side taken from the owning tetrahedron, not from the winding."""
    p = space.points
    cross = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    opposite = space.opposite_vertex(tri)
    inward = np.einsum("kx,kx->k", cross, p[opposite] - p[tri[:, 0]]) > 0
    cross[inward] *= -1.0
    return cross


def inflow_robin_p1(space: P2P1Space, w: np.ndarray, rho: float, triangles: np.ndarray | None = None,
                    degree: int = 5) -> sp.csr_matrix:
    """(N, N) -rho int_{Gamma, w.n < 0} (w . n) psi_k psi_l over the boundary triangles (K, 3)
    (default: all boundary triangles), n outward, w the P2 velocity (n_p2, 3): the Robin term
    of the pressure convection-diffusion operator on the inflow boundary (Elman, Silvester and
    Wathen 2014, section 9.2.2). Positive semi-definite; only the inflow parts (w . n < 0 at a
    quadrature point) contribute, so walls (w = 0) and the outflow add nothing."""
    tri = space.boundary_triangles if triangles is None else np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    cross = _outward_area_vectors(space, tri)                          # 2 area n
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / (2.0 * area)[:, None]
    lam, wq = triangle_rule(degree)                                    # (Q, 3), (Q,)
    phi = p2_triangle_basis(lam)                                       # (Q, 6)
    wn = np.einsum("qi,kix,kx->kq", phi, w[space.face_p2(tri)], normal)                # (K, Q)
    inflow = np.minimum(wn, 0.0)
    local = -rho * np.einsum("q,kq,qa,qb->kab", wq, inflow, lam, lam) * area[:, None, None]
    return scatter(local, tri, tri, (space.n_vertices, space.n_vertices))


def load_vector(space: P2P1Space, force, degree: int = 5) -> np.ndarray:
    """(n_p2, 3) load int f . phi_i e_a for a body force callable f(x (n, 3)) -> (n, 3) (N/m^3 -> N)."""
    bary, w = tet_rule(degree)
    x = np.einsum("ql,mlx->mqx", bary, space.points[space.tets])       # (M, Q, 3)
    f = np.asarray(force(x.reshape(-1, 3)), dtype=np.float64)
    if f.shape != (x.shape[0] * x.shape[1], 3) or not np.all(np.isfinite(f)):
        raise ValueError(f"body force must return finite (n, 3) values, got shape {f.shape}")
    f = f.reshape(len(space.tets), len(w), 3)
    local = np.einsum("q,qi,mqa->mia", w, p2_basis(bary), f) * space.volumes[:, None, None]
    out = np.zeros((space.n_p2, 3))
    for a in range(3):
        out[:, a] = np.bincount(space.tet_p2.ravel(), weights=local[:, :, a].ravel(), minlength=space.n_p2)
    return out


def face_normal_integrals(space: P2P1Space, triangles: np.ndarray) -> np.ndarray:
    """(n_p2, 3) c with c[i] = int_Gamma phi_i n dS over the boundary triangles (K, 3), n outward.

    The outward direction is taken from the owning tetrahedron, not from the winding. On a flat
    triangle the P2 vertex functions integrate to zero and each edge function to area / 3.
    c[:, a] . u[:, a] summed over a is the flux int u . n (m^3/s for m/s, m).
    """
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    cross = _outward_area_vectors(space, tri)                          # 2 area n
    dofs = space.face_p2(tri)[:, 3:]                                    # (K, 3) edge dofs
    out = np.zeros((space.n_p2, 3))
    for a in range(3):
        out[:, a] = np.bincount(dofs.ravel(), weights=np.repeat(cross[:, a] / 6.0, 3), minlength=space.n_p2)
    return out


def face_p2_mass_integrals(space: P2P1Space, triangles: np.ndarray, degree: int = 2) -> np.ndarray:
    """(n_p2,) int_Gamma phi_i dS over the triangles (K, 3) (m^2); exact for flat triangles."""
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    p = space.points
    area = 0.5 * np.linalg.norm(np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]), axis=1)
    bary, w = triangle_rule(degree)
    local = area[:, None] * (w @ p2_triangle_basis(bary))[None, :]
    return np.bincount(space.face_p2(tri).ravel(), weights=local.ravel(), minlength=space.n_p2)
