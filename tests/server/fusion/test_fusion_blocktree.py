"""Block-tree systems: the schedule orders children before parents; solve and marginals equal the
dense solve and inverse of the same matrix."""

from __future__ import annotations

import numpy as np
import pytest

from api.joints import BONE_PAIRS, N_BODY, PELVIS
from server.fusion.blocktree import BlockTree, block_tree, tree_factor, tree_marginals, tree_solve


def _random_system(tree: BlockTree, d: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """diag (n, d, d), off (n, d, d) and the dense matrix (n·d, n·d) of a random positive definite
    system with off-diagonal blocks only between tree neighbours."""
    rng = np.random.default_rng(seed)
    n = tree.parent.shape[0]
    off = np.zeros((n, d, d))
    H = np.zeros((n, d, n, d))
    for c in range(n):
        p = tree.parent[c]
        if p >= 0:
            off[c] = rng.normal(size=(d, d))
            H[p, :, c, :] = off[c]
            H[c, :, p, :] = off[c].T
    diag = np.zeros((n, d, d))
    for j in range(n):
        M = rng.normal(size=(d, d))
        # diagonally dominant by more than the neighbours' blocks: positive definite
        diag[j] = M @ M.T + (0.5 + np.abs(H[j].reshape(d, -1)).sum(axis=1).max()) * np.eye(d)
        H[j, :, j, :] = diag[j]
    return diag, off, H.reshape(n * d, n * d)


def test_body_schedule_orders_children_before_parents() -> None:
    tree = block_tree(BONE_PAIRS, N_BODY, root=PELVIS)
    assert tree.parent[PELVIS] == -1 and list(tree.order).count(PELVIS) == 1 and tree.order[-1] == PELVIS
    assert sorted(tree.order.tolist()) == list(range(N_BODY))
    position = {int(j): i for i, j in enumerate(tree.order)}
    for c in range(N_BODY):
        p = tree.parent[c]
        if p >= 0:
            assert position[c] < position[int(p)]
            assert sorted(BONE_PAIRS[tree.edge[c]].tolist()) == sorted([c, int(p)])
    assert np.sum(tree.parent >= 0) == len(BONE_PAIRS)


def test_forest_gets_a_root_per_component_and_a_cycle_is_refused() -> None:
    tree = block_tree(np.array([[0, 1], [1, 2], [3, 4]]), 6, root=2)
    assert tree.parent.tolist() == [1, 2, -1, -1, 3, -1]
    with pytest.raises(ValueError, match="cycle"):
        block_tree(np.array([[0, 1], [1, 2], [2, 0]]), 3)


@pytest.mark.parametrize(("edges", "n", "root", "d"), [
    (BONE_PAIRS, N_BODY, PELVIS, 3),
    (BONE_PAIRS, N_BODY, 0, 2),  # another root: same answer
    (np.array([[0, 1], [1, 2], [3, 4], [4, 5], [4, 6]]), 8, 4, 3),  # a forest with an isolated node
])
def test_solve_and_marginals_equal_dense(edges: np.ndarray, n: int, root: int, d: int) -> None:
    tree = block_tree(edges, n, root)
    diag, off, H = _random_system(tree, d, seed=n + d)
    rhs = np.random.default_rng(1).normal(size=(n, d))
    a_inv, W = tree_factor(tree.parent, tree.order, diag, off)
    x = tree_solve(tree.parent, tree.order, off, a_inv, W, rhs)
    np.testing.assert_allclose(x, np.linalg.solve(H, rhs.reshape(-1)).reshape(n, d), rtol=1e-10, atol=1e-12)
    inv = np.linalg.inv(H).reshape(n, d, n, d)
    np.testing.assert_allclose(tree_marginals(tree.parent, tree.order, a_inv, W),
                               np.stack([inv[j, :, j] for j in range(n)]), rtol=1e-10, atol=1e-12)


def test_pivoting_handles_a_block_with_zero_leading_entry() -> None:
    # [[0, 1], [1, 0]] is invertible but has no usable first pivot without row exchange.
    tree = block_tree(np.zeros((0, 2), np.int64), 1)
    diag = np.array([[[0.0, 1.0], [1.0, 0.0]]])
    a_inv, W = tree_factor(tree.parent, tree.order, diag, np.zeros_like(diag))
    np.testing.assert_allclose(a_inv[0], np.linalg.inv(diag[0]))
    np.testing.assert_allclose(tree_solve(tree.parent, tree.order, np.zeros_like(diag), a_inv, W,
                                          np.array([[2.0, 3.0]])), [[3.0, 2.0]])
