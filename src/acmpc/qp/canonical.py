"""A qpsolvers.Problem checked and brought to one canonical form (CSC, finite-row bookkeeping, residuals)."""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp


# --------------------------------------------------------------------------
# Problem canonicalisation and checks
# --------------------------------------------------------------------------


def _csc(M: Any, shape: tuple[int, int], name: str) -> sp.csc_matrix:
    """Canonical CSC (sorted indices, no duplicates, explicit zeros kept).

    A dense array becomes a CSC with the *full* pattern so that its pattern
    does not depend on its values.
    """
    if sp.issparse(M):
        if M.format != "csc" or not isinstance(M, sp.csc_matrix):
            M = sp.csc_matrix(M)
        if not M.has_canonical_format:
            M = M.copy()
            M.sum_duplicates()
    else:
        D = np.asarray(M, dtype=float)
        if D.ndim == 1:
            D = D.reshape(1, -1)
        m, n = D.shape
        indptr = np.arange(n + 1, dtype=np.int64) * m
        indices = np.tile(np.arange(m, dtype=np.int64), n)
        M = sp.csc_matrix((D.ravel(order="F"), indices, indptr), shape=(m, n))
    if M.shape != shape:
        raise ValueError(f"{name} has shape {M.shape}, expected {shape}")
    if M.dtype != np.float64:
        M = M.astype(np.float64)
    return M


def _vec(v: Any, size: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size != size:
        raise ValueError(f"{name} has {a.size} entries, expected {size}")
    return a


class _Canon:
    """A validated, canonical view of a qpsolvers.Problem.

    Values are untouched except one case: a row of G that is all zeros with h only
    rounding-noise negative (0 <= -7e-18, seen in the LIPMWALK problems of the
    external set) gets h = 0; some backends (proxsuite sparse, OSQP) report such a
    problem infeasible.  The row stays, so the dual sizes do not change.  A zero row
    with a clearly negative h is reported by `trivially_infeasible`."""

    ZERO_ROW_TOL = 1e-12  # [relative to max(1, |h|_inf)] below this a zero row's negative h is noise

    def __init__(self, problem: qpsolvers.Problem):
        P, q, G, h, A, b, lb, ub = problem.unpack()
        self.q = _vec(q, np.size(q), "q")
        n = self.n = self.q.size
        self.P = _csc(P, (n, n), "P")
        if G is not None and (G.shape[0] if hasattr(G, "shape") and np.ndim(G) == 2 else 1) > 0:
            if h is None:
                raise ValueError("G is set but h is None")
            h = np.asarray(h, dtype=float).reshape(-1)
            self.G = _csc(G, (h.size, n), "G")
            self.h = h
            # only a zero row with h < 0 matters (rounding noise to clear, or infeasible): look for zero rows
            # among those rows only, and not at all when every h >= 0 (most MPC ticks)
            neg = np.flatnonzero(h < 0)
            if neg.size:
                nnz = np.bincount(self.G.indices[self.G.data != 0], minlength=h.size)
                self.zero_rows = neg[nnz[neg] == 0]
            else:
                self.zero_rows = neg
            if self.zero_rows.size:
                hz = h[self.zero_rows]
                tol = self.ZERO_ROW_TOL * max(1.0, float(np.max(np.abs(h[np.isfinite(h)]), initial=0.0)))
                noise = self.zero_rows[(hz < 0) & (hz >= -tol)]
                if noise.size:
                    self.h = h.copy()
                    self.h[noise] = 0.0
        else:
            self.G, self.h = None, np.zeros(0)
            self.zero_rows = np.zeros(0, int)
        if A is not None and (A.shape[0] if hasattr(A, "shape") and np.ndim(A) == 2 else 1) > 0:
            if b is None:
                raise ValueError("A is set but b is None")
            b = np.asarray(b, dtype=float).reshape(-1)
            self.A = _csc(A, (b.size, n), "A")
            self.b = b
        else:
            self.A, self.b = None, np.zeros(0)
        self.lb = np.full(n, -np.inf) if lb is None else _vec(lb, n, "lb")
        self.ub = np.full(n, np.inf) if ub is None else _vec(ub, n, "ub")
        self.has_lb = lb is not None and bool(np.isfinite(self.lb).any())
        self.has_ub = ub is not None and bool(np.isfinite(self.ub).any())
        self.m_in = self.h.size
        self.m_eq = self.b.size
        self.pattern: bytes | None = None  # the caller's pattern token (`QPBackend.solve`), if any

    @cached_property
    def box_idx(self) -> np.ndarray:
        """Indices of the variables with a finite bound (computed on first use: only some backends ask)."""
        return np.flatnonzero(np.isfinite(self.lb) | np.isfinite(self.ub))

    # -- checks ------------------------------------------------------------
    def data_error(self) -> str | None:
        """A message if the data hold NaN or -inf where not allowed."""
        arrays = (
            ("P", self.P.data),
            ("q", self.q),
            ("G", self.G.data if self.G is not None else None),
            ("A", self.A.data if self.A is not None else None),
            ("b", self.b),
        )
        # one sum per array: finite unless an entry is NaN or inf (or the sum overflows: then look closer)
        total = sum(float(np.sum(arr)) for _, arr in arrays if arr is not None)
        if not np.isfinite(total):
            for name, arr in arrays:
                if arr is not None and not np.all(np.isfinite(arr)):
                    return f"non-finite values in {name}"
        for name, arr in (("h", self.h), ("lb", self.lb), ("ub", self.ub)):
            if np.isnan(arr).any():
                return f"NaN in {name}"
        return None

    def trivially_infeasible(self) -> str | None:
        if (self.h == -np.inf).any():
            return "h contains -inf"
        if self.zero_rows.size and (self.h[self.zero_rows] < 0).any():
            i = int(self.zero_rows[self.h[self.zero_rows] < 0][0])
            return f"row {i} of G is zero but h[{i}] = {self.h[i]:g} < 0"
        if (self.lb > self.ub).any():
            i = int(np.flatnonzero(self.lb > self.ub)[0])
            return f"lb > ub at index {i} ({self.lb[i]} > {self.ub[i]})"
        if (self.lb == np.inf).any() or (self.ub == -np.inf).any():
            return "lb = +inf or ub = -inf"
        return None

    # -- structure -----------------------------------------------------------
    def key(self, with_pattern: bool = True) -> tuple:
        """Everything that must be identical for an in-place update.

        With the caller's pattern token it is one bytes string: the token stands for the index arrays."""
        if self.pattern is not None:
            return (b"".join((
                repr((self.n, self.m_eq, self.m_in, self.has_lb, self.has_ub, with_pattern)).encode(),
                np.isfinite(self.lb).tobytes(), np.isfinite(self.ub).tobytes(), np.isfinite(self.h).tobytes(),
                b"|" + self.pattern if with_pattern else b"")),)
        parts: list[Any] = [self.n, self.m_eq, self.m_in, self.has_lb, self.has_ub]
        parts += [np.isfinite(self.lb), np.isfinite(self.ub), np.isfinite(self.h)]
        if with_pattern:
            for M in (self.P, self.G, self.A):
                parts += [None, None] if M is None else [M.indptr, M.indices]
        return tuple(parts)

    def box_selector(self) -> sp.csc_matrix:
        """Rows of the identity for the variables with a finite bound."""
        k = self.box_idx.size
        indptr = np.zeros(self.n + 1, dtype=np.int64)
        indptr[self.box_idx + 1] = 1
        return sp.csc_matrix(
            (np.ones(k), np.arange(k, dtype=np.int32), np.cumsum(indptr)), shape=(k, self.n)
        )

    # -- residual ------------------------------------------------------------
    def primal_residual(self, x: np.ndarray) -> float:
        if x is None or x.shape != (self.n,) or not np.isfinite(x).all():
            return float("inf")
        # x and the matrices are finite (`data_error`), so G x - h has no inf - inf: no invalid operation
        r = 0.0
        if self.A is not None:
            r = max(r, float(np.abs(self.A @ x - self.b).max()))
        if self.G is not None:
            r = max(r, float((self.G @ x - self.h).max()))
        if self.n:
            r = max(r, float((self.lb - x).max()), float((x - self.ub).max()))
        return r

    def residual_scale(self) -> float:
        return residual_scale(self.h, self.b)


def residual_scale(h: np.ndarray, b: np.ndarray) -> float:
    """max(1, |h|_inf over finite entries, |b|_inf): the scale of the residual tolerance."""
    s = 1.0
    hf = h[np.isfinite(h)]
    if hf.size:
        s = max(s, float(np.max(np.abs(hf))))
    if b.size:
        s = max(s, float(np.max(np.abs(b))))
    return s


def _keys_equal(a: tuple | None, b: tuple | None) -> bool:
    if a is None or b is None or len(a) != len(b):
        return False
    for u, v in zip(a, b):
        if isinstance(u, np.ndarray) or isinstance(v, np.ndarray):
            if not (isinstance(u, np.ndarray) and isinstance(v, np.ndarray)):
                return False
            if u.shape != v.shape or not np.array_equal(u, v):
                return False
        elif u != v:
            return False
    return True


def _key_digest(key: tuple) -> bytes:
    """Bytes that identify a `_Canon.key` (for looking patterns up)."""
    if len(key) == 1 and isinstance(key[0], bytes):  # a key made with the caller's pattern token
        return b"T:" + key[0]
    return b"|".join(k.tobytes() + str(k.dtype).encode() if isinstance(k, np.ndarray) else repr(k).encode() for k in key)


def _copy_key(key: tuple) -> tuple:
    return tuple(k.copy() if isinstance(k, np.ndarray) else k for k in key)


class _RowStack:
    """Vertical stack of canonical CSC blocks with a frozen pattern.

    Built once per pattern; afterwards the stacked data vector is a single
    gather ``concatenate(block datas)[perm]``, explicit zeros included.
    """

    def __init__(self, blocks: list[sp.csc_matrix], n: int):
        rows, cols, off = [], [], 0
        for B in blocks:
            cols.append(np.repeat(np.arange(n), np.diff(B.indptr)))
            rows.append(B.indices.astype(np.int64) + off)
            off += B.shape[0]
        r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        c = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
        self.perm = np.lexsort((r, c))
        self.indices = r[self.perm].astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(c, minlength=n))]).astype(np.int32)
        self.shape = (off, n)

    def data(self, datas: list[np.ndarray]) -> np.ndarray:
        if not datas:
            return np.zeros(0)
        return np.concatenate(datas)[self.perm]

    def matrix(self, datas: list[np.ndarray]) -> sp.csc_matrix:
        return sp.csc_matrix((self.data(datas), self.indices, self.indptr), shape=self.shape)


def _upper_triangle_index(P: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Positions in P.data of the upper triangle (row <= col), and its indptr."""
    n = P.shape[1]
    cols = np.repeat(np.arange(n), np.diff(P.indptr))
    idx = np.flatnonzero(P.indices <= cols)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[idx], minlength=n))]).astype(np.int32)
    return idx, indptr


def _row_subset_index(M: sp.csc_matrix, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gather map for ``M[keep]`` with the pattern frozen: (data index, indices, indptr)."""
    n = M.shape[1]
    new_row = np.full(M.shape[0], -1, dtype=np.int64)
    new_row[keep] = np.arange(keep.size)
    cols = np.repeat(np.arange(n), np.diff(M.indptr))
    idx = np.flatnonzero(new_row[M.indices] >= 0)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[idx], minlength=n))]).astype(np.int32)
    return idx, new_row[M.indices[idx]].astype(np.int32), indptr


def _expand_box(n: int, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = np.zeros(n)
    out[idx] = values
    return out


def _exc_text(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
