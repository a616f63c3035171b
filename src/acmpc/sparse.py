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
        self._all_rows = np.concatenate(self._rows) if self._rows else np.zeros(0, np.int64)
        self._all_cols = np.concatenate(self._cols) if self._cols else np.zeros(0, np.int64)
        self._full = _csc_structure(self._all_rows, self._all_cols, self.shape)
        self._sub_cache: dict[bytes, _Structure] = {}
        self.values = np.zeros(self._size)

    def set(self, name: str, values) -> None:
        """Write block ``name``'s values (broadcast to the block's size)."""
        sl = self._slices[name]
        size = sl.stop - sl.start
        v = np.asarray(values, dtype=float)
        if v.size == size:  # the block's own size: a plain copy
            self.values[sl] = v.reshape(size)
        else:
            self.values[sl] = np.broadcast_to(v.ravel() if v.ndim else v, (size,))

    def block(self, name: str) -> np.ndarray:
        """Writable view of block ``name``'s values (flat, in the order its triplets were added)."""
        return self.values[self._slices[name]]

    def matrix(self) -> sp.csc_matrix:
        """The current values as a CSC matrix with the fixed pattern (duplicates summed)."""
        return self._full.assemble(self.values)

    def submatrix(
        self, rows: np.ndarray, cols: np.ndarray, drop: dict[str, np.ndarray] | None = None, key: bytes | None = None
    ) -> sp.csc_matrix:
        """The current values restricted to ``rows`` x ``cols``, renumbered.

        ``rows`` and ``cols`` are boolean masks (kept in their natural order)
        or integer index arrays listing the kept rows / columns in the order
        they take in the result (e.g. stage by stage, which lets a multistage
        KKT solver see the block structure).  ``drop`` maps block names to
        boolean masks (broadcast to the block's value shape) of entries known
        to be zero at this tick; they leave the pattern.  Sub-patterns are
        cached by their selections (or by ``key``, which the caller guarantees
        identifies them), so a schedule that repeats costs one ``bincount``
        per matrix.
        """
        drop = drop or {}
        if key is None:
            key = rows.tobytes() + b"|" + cols.tobytes() + b"".join(k.encode() + np.asarray(v).tobytes() for k, v in sorted(drop.items()))
        st = self._sub_cache.get(key)
        if st is None:
            new_row = _renumber(rows, self.shape[0])
            new_col = _renumber(cols, self.shape[1])
            ok = (new_row[self._all_rows] >= 0) & (new_col[self._all_cols] >= 0)
            for name, mask in drop.items():
                sl = self._slices[name]
                ok[sl] &= ~np.asarray(mask, bool).ravel()  # mask has the block's value shape
            sel = np.flatnonzero(ok)
            shape = (int((new_row >= 0).sum()), int((new_col >= 0).sum()))
            st = _csc_structure(new_row[self._all_rows[sel]], new_col[self._all_cols[sel]], shape, sel)
            if len(self._sub_cache) > 4096:
                self._sub_cache.clear()
            self._sub_cache[key] = st
        return st.assemble(self.values)

    def row_order(self, col_key: np.ndarray) -> np.ndarray:
        """Rows sorted by the smallest ``col_key`` among their structural entries (ties keep row order).

        With ``col_key`` the stage of each column, this puts each constraint
        row in the stage of its first variable."""
        first = np.full(self.shape[0], np.inf)
        np.minimum.at(first, self._all_rows, np.asarray(col_key, float)[self._all_cols])
        return np.argsort(first, kind="stable")


def _renumber(sel: np.ndarray, size: int) -> np.ndarray:
    """New index of each of ``size`` entries (-1: dropped) for a boolean mask or an ordered index array."""
    sel = np.asarray(sel)
    if sel.dtype == bool:
        return np.where(sel, np.cumsum(sel) - 1, -1)
    out = np.full(size, -1, np.int64)
    out[sel] = np.arange(sel.size)
    return out


class _Structure:
    """CSC structure of a set of triplets: where each triplet's value is summed."""

    def __init__(self, slot, indices, indptr, nnz, shape, sel):
        self.slot, self.indices, self.indptr, self.nnz, self.shape, self.sel = slot, indices, indptr, nnz, shape, sel

    def assemble(self, values: np.ndarray) -> sp.csc_matrix:
        v = values if self.sel is None else values[self.sel]
        data = np.bincount(self.slot, weights=v, minlength=self.nnz)
        return csc_from_arrays(data, self.indices.copy(), self.indptr.copy(), self.shape)


def _csc_direct(data: np.ndarray, indices: np.ndarray, indptr: np.ndarray, shape: tuple[int, int]) -> sp.csc_matrix:
    m = sp.csc_matrix.__new__(sp.csc_matrix)
    m._shape = (int(shape[0]), int(shape[1]))
    m.data, m.indices, m.indptr = data, indices, indptr
    return m


def _direct_works() -> bool:
    """Whether this scipy accepts a CSC matrix built without its (format-checking) constructor."""
    try:
        m = _csc_direct(np.array([1.0, 2.0]), np.array([0, 1], np.int32), np.array([0, 1, 2], np.int32), (2, 2))
        return m.shape == (2, 2) and m.nnz == 2 and np.array_equal(m.toarray(), np.diag([1.0, 2.0])) and \
            np.array_equal(m @ np.ones(2), [1.0, 2.0])
    except Exception:  # noqa: BLE001 - any failure: use the constructor
        return False


_DIRECT = _direct_works()


def csc_from_arrays(data: np.ndarray, indices: np.ndarray, indptr: np.ndarray, shape: tuple[int, int]) -> sp.csc_matrix:
    """CSC matrix on arrays already in canonical CSC form (sorted, no duplicates: as `_csc_structure` makes them).

    Skips scipy's format check (~10 us of a ~15 us constructor, three times per MPC tick) where this scipy
    allows it; the constructor otherwise."""
    m = _csc_direct(data, indices, indptr, shape) if _DIRECT else sp.csc_matrix((data, indices, indptr), shape=shape)
    m.has_canonical_format = True  # sorted, no duplicates: spares consumers the check
    return m


def _csc_structure(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], sel: np.ndarray | None = None) -> _Structure:
    keys = cols.astype(np.int64) * shape[0] + rows
    unique, slot = np.unique(keys, return_inverse=True)
    indices = (unique % max(shape[0], 1)).astype(np.int32)
    counts = np.bincount((unique // max(shape[0], 1)).astype(np.int64), minlength=shape[1])
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    return _Structure(slot, indices, indptr, unique.size, shape, sel)
