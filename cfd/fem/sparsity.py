"""The CSR pattern of element matrices on one dof map, built once and reused.

A Navier-Stokes solve assembles the convection, Newton and streamline-diffusion matrices again
at every Picard / Newton step and backtracking trial. Summing element matrices through a COO
matrix sorts all M a^2 entries each time; with the pattern and the position of every element
entry in it known, an assembly is one weighted bincount.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class ElementPattern:
    """Where the entries of element matrices on `dofs` land in the summed CSR matrix.

    dofs: (M, a) global dof ids per element, n: number of dofs. The pattern is that of
    sum_e P_e^T L_e P_e: (n, n) with every pair of dofs sharing an element, column indices sorted.
    """

    def __init__(self, dofs: np.ndarray, n: int) -> None:
        dofs = np.asarray(dofs, dtype=np.int64)
        m, a = dofs.shape
        rows = np.broadcast_to(dofs[:, :, None], (m, a, a)).ravel()
        cols = np.broadcast_to(dofs[:, None, :], (m, a, a)).ravel()
        keys, inverse = np.unique(rows * n + cols, return_inverse=True)
        self.n, self.width, self.nnz = int(n), a, len(keys)
        # the blocked (3 n, 3 n) pattern holds 9 nnz entries: its offsets must fit the index type too
        index = np.int32 if 9 * self.nnz < 2 ** 31 - 1 and 3 * n < 2 ** 31 - 1 else np.int64
        self.position = inverse.astype(index)                 # (M a a,) place of each element entry
        self.indices = (keys % n).astype(index)
        row_of = keys // n
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(row_of, minlength=n))]).astype(index)
        self._row_of = row_of.astype(index)
        self._blocks: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def _sum(self, local: np.ndarray) -> np.ndarray:
        return np.bincount(self.position, weights=np.ascontiguousarray(local).ravel(), minlength=self.nnz)

    def assemble(self, local: np.ndarray) -> sp.csr_matrix:
        """(n, n) CSR sum of the element matrices local (M, a, a)."""
        if local.shape != (len(self.position) // self.width ** 2, self.width, self.width):
            raise ValueError(f"element matrices of shape {local.shape} do not fit this pattern")
        mat = sp.csr_matrix((self._sum(local), self.indices.copy(), self.indptr.copy()), shape=(self.n, self.n))
        mat.has_sorted_indices = True
        return mat

    def _block_layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Indptr and indices of the 3 x 3 blocked (3 n, 3 n) pattern, and for each scalar entry
        its offset within a block row and its row's length: block (p, q) of scalar entry k goes to
        p 3 nnz + offset[k] + q length[k]."""
        if self._blocks is None:
            n, nnz = self.n, self.nnz
            lengths = np.diff(self.indptr)
            start = 3 * self.indptr[:-1]
            offset = start[self._row_of] + (np.arange(nnz) - self.indptr[:-1][self._row_of])
            length = lengths[self._row_of]
            # block row p, scalar row i: the columns of row i shifted by 0, n, 2 n in turn
            indices = np.empty(3 * nnz, dtype=self.indices.dtype)
            for q in range(3):
                indices[offset + q * length] = self.indices + q * n
            indptr = np.concatenate([3 * self.indptr[:-1] + p * 3 * nnz for p in range(3)] + [[9 * nnz]])
            self._blocks = (indptr.astype(self.indices.dtype), np.tile(indices, 3), offset, length)
        return self._blocks

    def assemble_blocks(self, local: np.ndarray) -> sp.csr_matrix:
        """(3 n, 3 n) CSR with scalar block (p, q) the sum of local[:, p, q] (local (M, 3, 3, a, a))."""
        indptr, indices, offset, length = self._block_layout()
        data = np.empty(9 * self.nnz)
        for p in range(3):
            for q in range(3):
                data[p * 3 * self.nnz + offset + q * length] = self._sum(local[:, p, q])
        mat = sp.csr_matrix((data, indices.copy(), indptr.copy()), shape=(3 * self.n, 3 * self.n))
        mat.has_sorted_indices = True
        return mat
