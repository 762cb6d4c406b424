"""Symmetric block systems whose off-diagonal blocks follow a tree (a skeleton's bones), compiled
with numba.

The skeleton graph's information matrix has a d×d block per joint on the diagonal and one block
per bone between its two joints; the bones form a tree, so eliminating joints leaves first never
fills in a zero block. Solving and the marginal covariances (the diagonal blocks of the inverse)
then cost one d×d inverse per joint instead of a dense (n·d)² factorisation:

    up (children before parents), per child c of parent p, with H_pc = off[c], H_cp = H_pcᵀ:
        A_c = the child's diagonal block after its own children, W_c = A_c⁻¹ H_cp,
        A_p −= H_pc W_c,   b_p −= H_pc A_c⁻¹ b_c
    down (parents before children):
        x_c = A_c⁻¹ b_c − W_c x_p,   Σ_cc = A_c⁻¹ + W_c Σ_pp W_cᵀ

The last line holds because, with the subtree of c eliminated, x_c given its parent is Gaussian
with information A_c and mean A_c⁻¹ (b_c − H_cp x_p), independent of everything above.

Compiled rather than numpy: the 19-joint skeleton is 4 levels of 3×3 blocks, and batched numpy
calls on such blocks cost more in call overhead (a 3×3 batch inverse ~10 µs) than the dense 57×57
solve they would replace (measured: 170 µs vs 140 µs per step for 3 persons).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class BlockTree:
    """Elimination schedule of a forest over n nodes.

    parent (n,): parent node, −1 at a root; edge (n,): index of the edge to the parent, −1 at a root;
    order (n,): every node after all of its descendants (children first, roots last).
    """

    parent: NDArray[np.int64]
    edge: NDArray[np.int64]
    order: NDArray[np.int64]


def block_tree(edges: NDArray[np.int64], n: int, root: int = 0) -> BlockTree:
    """Schedule for the forest with `edges` (E, 2) between nodes 0…n−1, hung from `root` (its
    component) and from the lowest node of every other component. Raises ValueError on a cycle."""
    adj: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for e, (a, b) in enumerate(np.asarray(edges, dtype=np.int64).reshape(-1, 2).tolist()):
        adj[a].append((b, e))
        adj[b].append((a, e))
    parent = np.full(n, -1, dtype=np.int64)
    edge = np.full(n, -1, dtype=np.int64)
    seen = np.zeros(n, dtype=bool)
    visit: list[int] = []  # breadth first: parents before children
    for start in [root, *range(n)]:
        if seen[start]:
            continue
        seen[start] = True
        visit.append(start)
        i = len(visit) - 1
        while i < len(visit):
            a = visit[i]
            for b, e in adj[a]:
                if e == edge[a]:
                    continue
                if seen[b]:
                    raise ValueError(f"edges form a cycle through nodes {a} and {b}")
                seen[b] = True
                parent[b], edge[b] = a, e
                visit.append(b)
            i += 1
    return BlockTree(parent, edge, np.array(visit[::-1], dtype=np.int64))


@numba.njit(cache=True, inline="always")
def _inv_into(inv: NDArray[np.float64], A: NDArray[np.float64], M: NDArray[np.float64]) -> None:
    """inv = A⁻¹ of one small matrix by Gauss–Jordan elimination with partial pivoting (M: workspace)."""
    d = A.shape[0]
    M[:] = A
    inv[:] = 0.0
    for i in range(d):
        inv[i, i] = 1.0
    for col in range(d):
        piv = col
        for r in range(col + 1, d):
            if abs(M[r, col]) > abs(M[piv, col]):
                piv = r
        if piv != col:
            for c in range(d):
                M[col, c], M[piv, c] = M[piv, c], M[col, c]
                inv[col, c], inv[piv, c] = inv[piv, c], inv[col, c]
        s = 1.0 / M[col, col]
        for c in range(d):
            M[col, c] *= s
            inv[col, c] *= s
        for r in range(d):
            if r != col:
                f = M[r, col]
                if f != 0.0:
                    for c in range(d):
                        M[r, c] -= f * M[col, c]
                        inv[r, c] -= f * inv[col, c]


@numba.njit(cache=True, inline="always")
def _mat_mul_into(out: NDArray[np.float64], A: NDArray[np.float64], B: NDArray[np.float64], transpose_b: bool,
                  sign: float) -> None:
    """out += sign · A B (or A Bᵀ) for small square blocks, as plain loops (no BLAS call, no allocation)."""
    d = A.shape[0]
    for i in range(d):
        for j in range(d):
            acc = 0.0
            for k in range(d):
                acc += A[i, k] * (B[j, k] if transpose_b else B[k, j])
            out[i, j] += sign * acc


@numba.njit(cache=True, inline="always")
def _mat_vec_into(out: NDArray[np.float64], A: NDArray[np.float64], v: NDArray[np.float64], sign: float) -> None:
    """out += sign · A v."""
    d = A.shape[0]
    for i in range(d):
        acc = 0.0
        for k in range(d):
            acc += A[i, k] * v[k]
        out[i] += sign * acc


@numba.njit(cache=True)
def tree_factor(
    parent: NDArray[np.int64], order: NDArray[np.int64], diag: NDArray[np.float64], off: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Factorise one system: diag (n, d, d) diagonal blocks, off (n, d, d) with off[c] = H[parent(c), c]
    (ignored at roots). Returns A⁻¹ (n, d, d) of every node's eliminated block and W (n, d, d)
    = A_c⁻¹ H_cp (zero at roots)."""
    d = diag.shape[1]
    A = diag.copy()
    a_inv = np.empty_like(diag)
    W = np.zeros_like(diag)
    work = np.empty((d, d))
    for c in order:
        _inv_into(a_inv[c], A[c], work)
        p = parent[c]
        if p < 0:
            continue
        _mat_mul_into(W[c], a_inv[c], off[c], True, 1.0)
        _mat_mul_into(A[p], off[c], W[c], False, -1.0)
    return a_inv, W


@numba.njit(cache=True)
def tree_solve(
    parent: NDArray[np.int64], order: NDArray[np.int64], off: NDArray[np.float64], a_inv: NDArray[np.float64],
    W: NDArray[np.float64], rhs: NDArray[np.float64],
) -> NDArray[np.float64]:
    """x (n, d) with H x = rhs (n, d), from the factors of `tree_factor`."""
    n, d = rhs.shape
    b = rhs.copy()
    y = np.empty_like(rhs)
    for c in order:
        y[c] = 0.0
        _mat_vec_into(y[c], a_inv[c], b[c], 1.0)
        p = parent[c]
        if p >= 0:
            _mat_vec_into(b[p], off[c], y[c], -1.0)
    x = y.copy()
    for i in range(n - 1, -1, -1):
        c = order[i]
        p = parent[c]
        if p >= 0:
            _mat_vec_into(x[c], W[c], x[p], -1.0)
    return x


@numba.njit(cache=True)
def tree_marginals(
    parent: NDArray[np.int64], order: NDArray[np.int64], a_inv: NDArray[np.float64], W: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Diagonal blocks (n, d, d) of H⁻¹, from the factors of `tree_factor`."""
    S = a_inv.copy()
    WS = np.zeros(a_inv.shape[1:])
    for i in range(order.shape[0] - 1, -1, -1):
        c = order[i]
        p = parent[c]
        if p >= 0:
            WS[:] = 0.0
            _mat_mul_into(WS, W[c], S[p], False, 1.0)
            _mat_mul_into(S[c], WS, W[c], True, 1.0)
    return S
