"""A fixed sparsity pattern assembled from value blocks (no solver, no physics).

The MPC's QP keeps one pattern for a whole run (explicit zeros kept), so
persistent backends can update values in place.  A pattern is registered once
as blocks of (row, col) triplets; each tick only the values are written and
summed into CSC order with one ``bincount``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class SparsePattern:
    """Triplet blocks -> CSC matrix of shape ``shape`` with a fixed pattern."""

    def __init__(self, shape: tuple[int, int]):
        self.shape = shape
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._slices: dict[str, slice] = {}
        self._size = 0
        self._slot: np.ndarray | None = None

    def add(self, name: str, rows: np.ndarray, cols: np.ndarray) -> None:
        """Register block ``name``; ``rows`` and ``cols`` broadcast to one shape (its value shape)."""
        if name in self._slices:
            raise ValueError(f"block {name!r} registered twice")
        r, c = np.broadcast_arrays(np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))
        r, c = r.ravel(), c.ravel()
        if r.size and (r.min() < 0 or r.max() >= self.shape[0] or c.min() < 0 or c.max() >= self.shape[1]):
            raise ValueError(f"block {name!r} outside the {self.shape} matrix")
        self._rows.append(r)
        self._cols.append(c)
        self._slices[name] = slice(self._size, self._size + r.size)
        self._size += r.size

    def finalize(self) -> None:
        """Compute the CSC structure; call once after every block is added."""
        rows = np.concatenate(self._rows) if self._rows else np.zeros(0, np.int64)
        cols = np.concatenate(self._cols) if self._cols else np.zeros(0, np.int64)
        keys = cols * self.shape[0] + rows
        unique, self._slot = np.unique(keys, return_inverse=True)
        self._indices = (unique % self.shape[0]).astype(np.int32)
        counts = np.bincount((unique // self.shape[0]).astype(np.int64), minlength=self.shape[1])
        self._indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        self._nnz = unique.size
        self.values = np.zeros(self._size)

    def block(self, name: str) -> np.ndarray:
        """Writable view of block ``name``'s values (flat, in registration order)."""
        return self.values[self._slices[name]]

    def set(self, name: str, values) -> None:
        """Write block ``name``'s values (broadcast to the block's size)."""
        sl = self._slices[name]
        self.values[sl] = np.broadcast_to(np.asarray(values, dtype=float).ravel() if np.ndim(values) else values, (sl.stop - sl.start,))

    def matrix(self) -> sp.csc_matrix:
        """The current values as a CSC matrix with the fixed pattern (duplicates summed)."""
        data = np.bincount(self._slot, weights=self.values, minlength=self._nnz)
        return sp.csc_matrix((data, self._indices.copy(), self._indptr.copy()), shape=self.shape)
