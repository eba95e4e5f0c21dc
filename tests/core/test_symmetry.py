"""The minimal DAG under mirror symmetry: mirrors, canonical forms, minimality, expansion."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag import DAG
from svdag import format as svdag_format
from svdag.symmetric import (
    COSET_MIN,
    MASK_MIRROR,
    SymmetricDag,
    SymmetricLevel,
    mirror_leaves,
    to_plain,
)
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.builder.symmetry import plain_sizes, reduce_symmetric, symmetric_sizes

from ..paths import MESHES

ALL = 0xFF  # the invariance group of all 8 mirrors


def leaf_mirror_reference(leaves: NDArray[np.uint64], m: int) -> NDArray[np.uint64]:
    """Mirror 4x4x4 leaves bit by bit through the index mapping ``b = x + 4y + 16z``."""
    out = np.zeros_like(leaves)
    for b in range(64):
        x, y, z = b & 3, (b >> 2) & 3, b >> 4
        x, y, z = (3 - x if m & 1 else x), (3 - y if m & 2 else y), (3 - z if m & 4 else z)
        on = (leaves >> np.uint64(b)) & np.uint64(1)
        out |= on << np.uint64(x + 4 * y + 16 * z)
    return out


def flip(cube: NDArray[np.bool_], m: int) -> NDArray[np.bool_]:
    """A dense ``[x, y, z]`` cube mirrored by ``m``."""
    return np.flip(cube, axis=tuple(a for a in range(3) if (m >> a) & 1))


def stored_cubes(sym: SymmetricDag) -> list[list[NDArray[np.bool_]]]:
    """The dense sub-grid of every stored node, per level, root first (small grids only)."""
    bits = np.arange(64, dtype=np.uint64)
    on = ((sym.leaves[:, None] >> bits) & np.uint64(1)).astype(bool)
    cubes = list(on.reshape(-1, 4, 4, 4).transpose(0, 3, 2, 1))  # bits are [z, y, x]
    levels = [cubes]
    for li in reversed(range(len(sym.interior))):
        lvl, side = sym.interior[li], 1 << (sym.depth - li)
        first = lvl.first_child().tolist()
        parents = []
        for node in range(lvl.nodes):
            cube = np.zeros((side, side, side), dtype=bool)
            kids = zip(lvl.children[first[node] :], lvl.transforms[first[node] :], strict=False)
            present = [c for c in range(8) if (int(lvl.masks[node]) >> c) & 1]
            h = side // 2
            for c, (kid, t) in zip(present, kids, strict=False):
                x, y, z = (c & 1) * h, ((c >> 1) & 1) * h, (c >> 2) * h
                cube[x : x + h, y : y + h, z : z + h] = flip(cubes[int(kid)], int(t))
            parents.append(cube)
        cubes = parents
        levels.insert(0, cubes)
    return levels


def assert_minimal_and_groups(sym: SymmetricDag) -> None:
    """By brute force over dense sub-grids: no two stored nodes of a level are equal under
    any mirror; each node's group is exactly the mirrors that leave it unchanged; every
    pointer's mirror is the smallest of its coset under its child's group."""
    for level, cubes in enumerate(stored_cubes(sym)):
        owner: dict[bytes, int] = {}
        for i, cube in enumerate(cubes):
            group = sum(1 << m for m in range(8) if np.array_equal(flip(cube, m), cube))
            assert int(sym.groups[level][i]) == group
            for m in range(8):
                assert owner.setdefault(flip(cube, m).tobytes(), i) == i
    for lvl, groups in zip(sym.interior, sym.groups[1:], strict=True):
        normal = COSET_MIN[groups[lvl.children], lvl.transforms]
        assert np.array_equal(normal, lvl.transforms)


def assert_same_dag(a: svdag_format.DagNodes, b: svdag_format.DagNodes) -> None:
    assert a.depth == b.depth
    assert len(a.interior) == len(b.interior)
    for la, lb in zip(a.interior, b.interior, strict=True):
        assert np.array_equal(la.masks, lb.masks)
        assert np.array_equal(la.children, lb.children)
    assert np.array_equal(a.leaves, b.leaves)


def grid_of(voxels: list[tuple[int, int, int]] | NDArray[np.int64], depth: int) -> DAG:
    return DAG.from_nodes(dag_from_voxels(np.asarray(voxels).reshape(-1, 3), depth))


@pytest.mark.parametrize("m", range(8))
def test_leaf_mirror_is_the_index_mapping(m: int) -> None:
    rng = np.random.default_rng(m)
    leaves = rng.integers(0, 2**63, 300, dtype=np.uint64) * np.uint64(2) + np.uint64(m & 1)
    leaves[:64] = np.uint64(1) << np.arange(64, dtype=np.uint64)
    assert np.array_equal(mirror_leaves(leaves, m), leaf_mirror_reference(leaves, m))


def test_leaf_mirrors_compose_by_xor_and_undo_themselves() -> None:
    leaves = np.random.default_rng(9).integers(0, 2**64, 200, dtype=np.uint64)
    for a, b in itertools.product(range(8), repeat=2):
        twice = mirror_leaves(mirror_leaves(leaves, a), b)
        assert np.array_equal(twice, mirror_leaves(leaves, a ^ b))
    for m in range(8):
        assert np.array_equal(mirror_leaves(mirror_leaves(leaves, m), m), leaves)


def test_mask_mirror_moves_child_c_to_c_xor_m() -> None:
    for m, mask in itertools.product(range(8), range(256)):
        expected = sum(1 << (c ^ m) for c in range(8) if (mask >> c) & 1)
        assert int(MASK_MIRROR[m, mask]) == expected
        assert int(MASK_MIRROR[m, MASK_MIRROR[m, mask]]) == mask


@pytest.mark.parametrize("depth", [3, 4])
def test_eight_corners_are_one_leaf(depth: int) -> None:
    top = (1 << depth) - 1
    corners = [(x * top, y * top, z * top) for z, y, x in itertools.product((0, 1), repeat=3)]
    dag = dag_from_voxels(np.array(corners), depth)
    sym = reduce_symmetric(dag)
    assert dag.level_nodes() == [1] + [8] * (depth - 2)
    assert sym.level_nodes() == [1] * (depth - 1)
    assert sym.leaves.tolist() == [1]
    assert int(sym.groups[0][0]) == ALL
    # Root child c is mirror c of the corner (0, 0, 0)'s subtree: a canonical node above a
    # leaf keeps its child in octant 0 (the smallest mirrored mask, 0x01).
    assert sym.interior[0].transforms.tolist() == list(range(8))
    assert [int(lvl.masks[0]) for lvl in sym.interior[1:]] == [0x01] * (depth - 3)
    assert_minimal_and_groups(sym)
    assert_same_dag(to_plain(sym), dag)


def test_one_corner_voxel_anywhere_stores_the_same_nodes() -> None:
    syms = []
    for corner in range(8):
        voxel = [15 * (corner & 1), 15 * ((corner >> 1) & 1), 15 * (corner >> 2)]
        dag = dag_from_voxels(np.array([voxel]), 4)
        sym = reduce_symmetric(dag)
        assert sym.root_transform == corner  # the stored subtree is voxel (0, 0, 0)
        assert_same_dag(to_plain(sym), dag)
        syms.append(sym)
    for sym in syms:
        assert sym.level_nodes() == [1, 1, 1]
        assert sym.leaves.tolist() == [1]
        assert [int(lvl.masks[0]) for lvl in sym.interior] == [0x01, 0x01]
        assert [int(lvl.transforms[0]) for lvl in sym.interior] == [0, 0]


def test_shape_symmetric_only_along_a_diagonal() -> None:
    # (x, y, z) -> (7 - x, 7 - y, z) maps the set onto itself; x or y alone does not.
    dag = dag_from_voxels(np.array([(0, 1, 0), (7, 6, 0)]), 3)
    sym = reduce_symmetric(dag)
    assert dag.level_nodes() == [1, 2]
    assert sym.level_nodes() == [1, 1]
    assert sym.leaves.tolist() == [1 << 4]  # voxel (0, 1, 0), the smallest of its orbit
    assert [int(g[0]) for g in sym.groups] == [0b1001, 1]
    # The grid's root holds the leaves in octants 0 and 3 (mask 0x09); the canonical root is
    # its mirror 1 (or 2: the same, as 1 ^ 2 is in the group), the smallest mask 0x06.
    assert sym.root_transform == 1
    assert sym.interior[0].masks.tolist() == [0b0110]
    assert sym.interior[0].transforms.tolist() == [1, 2]
    assert_minimal_and_groups(sym)
    assert_same_dag(to_plain(sym), dag)


def test_leaf_symmetric_only_along_a_diagonal() -> None:
    dag = dag_from_voxels(np.array([(0, 1, 0), (3, 2, 0)]), 2)
    sym = reduce_symmetric(dag)
    assert int(sym.groups[0][0]) == 0b1001
    assert sym.leaves.tolist() == [1 << 7 | 1 << 8]  # mirror x (or y) of it: (3,1,0), (0,2,0)
    assert sym.root_transform == 1  # the smallest of its coset {1, 2}
    assert_same_dag(to_plain(sym), dag)


def test_diagonal_invariance_merges_nodes_a_single_axis_test_misses() -> None:
    """A leaf D invariant under x ^ y only: mirror_x(D) == mirror_y(D). Node A holds D in
    octant 0 and mirror_x(D) in octant 7; B = mirror_{x^y}(A) holds D in octant 3 and
    mirror_y(D), i.e. mirror_x(D), in octant 4: equal to A up to a mirror only when the
    pointer mirror to D (1 composed with 3 = 2) is normalized by D's group (back to 1)."""
    leaf_d = [(0, 1, 0), (3, 2, 0)]
    leaf_dx = [(3 - x, y, z) for x, y, z in leaf_d]

    def place(local: list[tuple[int, int, int]], at: tuple[int, int, int]) -> list[list[int]]:
        return [[a + b for a, b in zip(v, at, strict=True)] for v in local]

    voxels = place(leaf_d, (0, 0, 0)) + place(leaf_dx, (4, 4, 4))  # A, root octant 0
    voxels += place(leaf_d, (12, 4, 0)) + place(leaf_dx, (8, 0, 4))  # B, root octant 1
    dag = dag_from_voxels(np.array(voxels), 4)
    sym = reduce_symmetric(dag)
    assert dag.level_nodes() == [1, 2, 2]
    assert sym.level_nodes() == [1, 1, 1]
    assert_minimal_and_groups(sym)
    assert_same_dag(to_plain(sym), dag)


def test_fully_symmetric_ball() -> None:
    i, j, k = np.indices((16, 16, 16))
    ball = (i - 7.5) ** 2 + (j - 7.5) ** 2 + (k - 7.5) ** 2 <= 6.5**2
    dag = dag_from_voxels(np.argwhere(ball), 4)
    sym = reduce_symmetric(dag)
    assert dag.level_nodes()[1] == 8
    assert sym.level_nodes()[:2] == [1, 1]
    assert int(sym.groups[0][0]) == ALL
    assert sym.root_transform == 0
    # Every octant of the ball has all 8 children: the slots decide, octant 7's node wins.
    assert sym.interior[0].transforms.tolist() == [c ^ 7 for c in range(8)]
    assert_minimal_and_groups(sym)
    assert np.array_equal(DAG.from_nodes(to_plain(sym)).to_dense(), ball)


def symmetrized(voxels: NDArray[np.int64], depth: int, mirrors: list[int]) -> NDArray[np.int64]:
    """The voxels together with their images under the given mirrors of the whole grid."""
    top = (1 << depth) - 1
    images = [np.where([(m >> a) & 1 for a in range(3)], top - voxels, voxels) for m in mirrors]
    return np.unique(np.concatenate([voxels, *images]), axis=0)


@pytest.mark.parametrize(
    ("depth", "count", "mirrors"),
    [
        (3, 6, []),
        (3, 40, []),
        (3, 150, []),
        (4, 30, []),
        (4, 300, []),
        (4, 1500, []),
        (4, 60, [3]),
        (4, 40, [5, 6, 3]),
        (4, 30, [1]),
    ],
)
def test_random_grids(depth: int, count: int, mirrors: list[int]) -> None:
    rng = np.random.default_rng(depth * 1000 + count)
    voxels = rng.integers(0, 1 << depth, (count, 3))
    if depth == 4 and not mirrors:  # cluster some voxels so that leaves repeat
        voxels = np.concatenate([voxels, (voxels[: count // 2] & 12) | 1])
    voxels = symmetrized(voxels, depth, mirrors)
    dag = dag_from_voxels(voxels, depth)
    sym = reduce_symmetric(dag)
    assert_same_dag(to_plain(sym), dag)
    dense = np.zeros((1 << depth,) * 3, dtype=bool)
    dense[tuple(voxels.T)] = True
    assert np.array_equal(DAG.from_nodes(to_plain(sym)).to_dense(), dense)
    assert_minimal_and_groups(sym)
    assert all(s <= p for s, p in zip(sym.level_nodes(), dag.level_nodes(), strict=True))
    for m in mirrors:
        assert (int(sym.groups[0][0]) >> m) & 1


@pytest.mark.parametrize("depth", [2, 3, 5])
def test_empty_grid(depth: int) -> None:
    dag = dag_from_voxels(np.zeros((0, 3), np.int64), depth)
    sym = reduce_symmetric(dag)
    assert sym.level_nodes() == dag.level_nodes()
    assert int(sym.groups[0][0]) == ALL
    assert_same_dag(to_plain(sym), dag)


def test_depth_two_root_leaf() -> None:
    dag = dag_from_voxels(np.array([(3, 0, 1)]), 2)
    sym = reduce_symmetric(dag)
    assert sym.leaves.tolist() == [1 << 16]  # voxel (0, 0, 1): mirror x of (3, 0, 1)
    assert sym.root_transform == 1
    assert_same_dag(to_plain(sym), dag)


def test_size_estimates_of_eight_corners() -> None:
    corners = np.array(list(itertools.product((0, 7), repeat=3)))
    dag = dag_from_voxels(corners, 3)
    plain, sym = plain_sizes(dag), symmetric_sizes(reduce_symmetric(dag))
    assert plain.wide_bytes == 4 * sum(dag.level_words())  # the .svdag v1 payload
    assert (plain.nodes, plain.pointers) == ([1, 8], 8)
    assert (plain.wide_bytes, plain.compact_bytes) == (100, 82)
    assert (sym.nodes, sym.pointers) == ([1, 1], 8)
    assert (sym.wide_bytes, sym.compact_bytes) == (44, 26)


def test_long_pointers_go_to_the_least_referenced_nodes() -> None:
    # 70000 pointers to 66000 leaves: leaves 0..3999 are referenced twice, the rest once.
    children = (np.arange(70000) % 66000).astype(np.uint32)
    level = svdag_format.InteriorLevel(masks=np.full(8750, 0xFF, np.uint8), children=children)
    dag = svdag_format.DagNodes(depth=3, interior=[level], leaves=np.ones(66000, np.uint64))
    base = 8 * 66000 + 2 * 8750 + 2 * 70000
    # 16 index bits: ranks past 65536 are 464 leaves referenced once.
    assert plain_sizes(dag).compact_bytes == base + 2 * 464
    groups = [np.ones(8750, np.uint8), np.ones(66000, np.uint8)]
    sym_level = SymmetricLevel(level.masks, children, np.zeros(70000, np.uint8))
    sym = SymmetricDag(3, [sym_level], dag.leaves, groups, 0)
    # 13 index bits: ranks past 8192 are 57808 pointers, to leaves referenced once.
    assert symmetric_sizes(sym).compact_bytes == base + 2 * (70000 - 8000 - 4192)


@pytest.mark.parametrize(
    "name", ["stanford_bunny.obj", "sponza_decimated.obj", "fandisk.obj", "teapot.obj"]
)
def test_shared_meshes(name: str) -> None:
    data = build_mesh(MESHES / name, BuildOptions(depth=8)).data
    dag = svdag_format.to_nodes(svdag_format.decode(data))
    sym = reduce_symmetric(dag)
    assert_same_dag(to_plain(sym), dag)
    assert all(s <= p for s, p in zip(sym.level_nodes(), dag.level_nodes(), strict=True))
    assert sym.level_nodes()[-1] < dag.level_nodes()[-1]
    assert symmetric_sizes(sym).wide_bytes < plain_sizes(dag).wide_bytes
