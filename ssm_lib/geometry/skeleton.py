"""Interior skeleton of a closed vessel surface on a voxel grid: its ends and medial paths between them.

The ends are the leaves of a level-set (Reeb) graph of the geodesic distance inside the vessel: the
interior voxels are cut into shells of equal geodesic distance from one extremity, the connected
pieces of each shell are the graph's nodes, and a piece with nothing beyond it is a vessel end.
A leaf is kept only when its branch is long enough, so segmentation bumps are not ends. Paths
between ends follow a shortest path through the interior weighted to stay near the medial axis
(TEASAR's penalty on the distance to the wall). This works on closed meshes whose end caps are
rounded by smoothing, where a search for flat patches fails (DESIGN.md, Cohort).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

_OFFSETS = np.array(
    [
        (dx, dy, dz)
        for dx in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dz in (-1, 0, 1)
        if (dx, dy, dz) > (0, 0, 0)
    ]
)  # the 13 forward neighbours of the 26-neighbourhood


@dataclass
class VoxelSkeleton:
    """Interior voxels of a vessel with their wall distance, graph and detected ends.

    ``coords`` (n, 3) voxel centres in mm; ``radius`` (n,) distance to the wall in mm;
    ``ends`` voxel indices of the vessel ends; ``branch_length`` (mm) of each end's branch from
    its junction (``inf`` for the extremity the shells started from).
    """

    coords: np.ndarray
    radius: np.ndarray
    edges: np.ndarray
    lengths: np.ndarray
    spacing: float
    ends: list[int] = field(default_factory=list)
    branch_length: list[float] = field(default_factory=list)
    _edge_csr: sparse.csr_matrix | None = field(default=None, repr=False, compare=False)

    def _graph(self, weights):
        """The graph with ``weights`` on its edges (CSR). The CSR structure (each stored
        entry's edge) is built once: the ends and paths take seven graphs of one skeleton."""
        if self._edge_csr is None:
            n = len(self.coords)
            edge = np.arange(1, len(self.edges) + 1, dtype=np.int64)  # 0 would not be stored
            self._edge_csr = sparse.csr_matrix(
                (edge, (self.edges[:, 0], self.edges[:, 1])), shape=(n, n)
            )
        g = self._edge_csr
        return sparse.csr_matrix((weights[g.data - 1], g.indices, g.indptr), shape=g.shape)

    def euclidean_distance(self, source: int) -> np.ndarray:
        """Geodesic distance (mm) inside the vessel from voxel ``source`` to every voxel."""
        return csgraph.dijkstra(self._graph(self.lengths), directed=False, indices=source)

    def medial_tree(self, source: int) -> np.ndarray:
        """Predecessors of the medial-axis-weighted shortest-path tree rooted at ``source``."""
        r = self.radius
        cost = 1.0 + 5000.0 * (1.0 - np.clip(r / r.max(), 0, 1)) ** 16  # TEASAR's penalty
        w = self.lengths * 0.5 * (cost[self.edges[:, 0]] + cost[self.edges[:, 1]])
        _, pred = csgraph.dijkstra(
            self._graph(w), directed=False, indices=source, return_predecessors=True
        )
        return pred

    @staticmethod
    def path(pred: np.ndarray, target: int) -> np.ndarray:
        """Voxel indices from ``target`` back to the tree's root."""
        out = [target]
        while pred[out[-1]] >= 0:
            out.append(int(pred[out[-1]]))
        return np.asarray(out, dtype=np.int64)


def voxelize(surface, spacing: float = 1.0):
    """Interior voxels of a closed surface: (mask[x, y, z] bool, origin (3,), spacing), padded by 2."""
    img = surface.voxelize_binary_mask(spacing=spacing)
    dims = np.asarray(img.dimensions)
    mask = np.asarray(img.point_data["mask"]).reshape(dims, order="F").astype(bool)
    mask = np.pad(mask, 2)
    origin = np.asarray(img.origin, dtype=float) - 2 * spacing
    return mask, origin, float(spacing)


def build_skeleton(surface, spacing: float = 1.0) -> VoxelSkeleton:
    """Voxelize a closed surface and build its interior graph (no ends yet)."""
    mask, origin, h = voxelize(surface, spacing)
    if mask.sum() < 50:
        raise ValueError(
            f"only {int(mask.sum())} interior voxels at {h} mm: the surface is not "
            "closed or is too small for this spacing"
        )
    dist = ndimage.distance_transform_edt(mask, sampling=h)
    index = -np.ones(mask.shape, dtype=np.int64)
    ijk = np.argwhere(mask)
    index[tuple(ijk.T)] = np.arange(len(ijk))
    edges, lengths = [], []
    nx, ny, nz = mask.shape
    for off in _OFFSETS:
        sl_a = tuple(slice(max(0, -o), n - max(0, o)) for o, n in zip(off, (nx, ny, nz)))
        sl_b = tuple(slice(max(0, o), n - max(0, -o)) for o, n in zip(off, (nx, ny, nz)))
        a, b = index[sl_a], index[sl_b]
        ok = (a >= 0) & (b >= 0)
        edges.append(np.stack([a[ok], b[ok]], axis=1))
        lengths.append(np.full(int(ok.sum()), h * float(np.linalg.norm(off))))
    edges, lengths = np.concatenate(edges), np.concatenate(lengths)
    # Keep the largest connected piece: voxel islands in thin places would be unreachable.
    n = len(ijk)
    _, lab = csgraph.connected_components(
        sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)),
        directed=False,
    )
    keep = lab == np.argmax(np.bincount(lab))
    new = -np.ones(n, dtype=np.int64)
    new[keep] = np.arange(int(keep.sum()))
    ok = keep[edges[:, 0]] & keep[edges[:, 1]]
    ijk = ijk[keep]
    return VoxelSkeleton(
        coords=origin + ijk * h,
        radius=dist[tuple(ijk.T)] - 0.5 * h,  # the EDT counts to the first outside voxel centre
        edges=new[edges[ok]],
        lengths=lengths[ok],
        spacing=h,
    )


def find_ends(
    sk: VoxelSkeleton,
    *,
    shell_width: float | None = None,
    min_branch_mm: float = 5.0,
    min_branch_radii: float = 1.0,
) -> VoxelSkeleton:
    """Detect the vessel ends of ``sk`` (in place; returns it).

    The first end is the voxel farthest (inside the vessel) from the widest point; the others are
    the leaves of the shell graph of the geodesic distance from it, kept when their branch, from
    the shell where it parts from another significant branch to its tip, is at least
    ``max(min_branch_mm, min_branch_radii * its radius)`` long.
    """
    w = shell_width or 2.0 * sk.spacing
    first = int(np.argmax(sk.euclidean_distance(int(np.argmax(sk.radius)))))
    d = sk.euclidean_distance(first)
    shell = np.floor(d / w).astype(np.int64)
    ei, ej = sk.edges[:, 0], sk.edges[:, 1]
    same = shell[ei] == shell[ej]
    n = len(d)
    g = sparse.coo_matrix((np.ones(int(same.sum())), (ei[same], ej[same])), shape=(n, n))
    ncomp, comp = csgraph.connected_components(g, directed=False)
    comp_shell = np.zeros(ncomp, dtype=np.int64)
    comp_shell[comp] = shell
    a, b = ei[~same], ej[~same]
    up = shell[a] < shell[b]
    lo = np.where(up, comp[a], comp[b])
    hi = np.where(up, comp[b], comp[a])
    # the distinct (lower, upper) piece pairs, in lexicographic order (as unique rows, faster)
    pairs = np.unique(lo * np.int64(ncomp) + hi)
    children: dict[int, list[int]] = {}
    parents: dict[int, list[int]] = {}
    for p, c in zip((pairs // ncomp).tolist(), (pairs % ncomp).tolist(), strict=True):
        children.setdefault(p, []).append(c)
        parents.setdefault(c, []).append(p)
    # Highest shell reachable above each piece, to tell real side branches from voxel noise.
    top = comp_shell.copy()
    for c in np.argsort(-comp_shell):
        for p in parents.get(int(c), ()):
            top[p] = max(top[p], top[c])
    comp_rmax = np.zeros(ncomp)
    np.maximum.at(comp_rmax, comp, sk.radius)

    def vessel_radius(c: int) -> float:
        # The wall distance within a piece near a closed end is capped by the end itself: look
        # up to 20 mm back along the vessel for its radius.
        r = comp_rmax[c]
        for _ in range(int(20.0 / w)):
            if not parents.get(c):
                break
            c = parents[c][0]
            r = max(r, comp_rmax[c])
        return r

    def significant(ch: int, base: int) -> bool:
        # A side branch counts when it reaches beyond the wall of the vessel it leaves: the bulges
        # of the aortic sinuses at a closed root do not, so the root stays one end.
        reach = (top[ch] - comp_shell[base]) * w
        return reach >= max(min_branch_mm, min_branch_radii * vessel_radius(base))

    best: dict[int, tuple] = {}  # chain start -> (leaf, tip voxel, length, preference)
    order = np.argsort(comp, kind="stable")
    starts = np.searchsorted(comp[order], np.arange(ncomp + 1))
    for leaf in range(ncomp):
        if leaf in children or comp_shell[leaf] == 0:
            continue
        # Walk down towards the first end until another significant branch parts from this one.
        c, rmax, junction, steps, r_tip = leaf, comp_rmax[leaf], None, 0, comp_rmax[leaf]
        while parents.get(c):
            p = max(parents[c], key=lambda q: top[q])
            if any(significant(ch, p) for ch in children[p] if ch != c):
                junction = p
                break
            c = p
            rmax = max(rmax, comp_rmax[c])
            steps += 1
            if steps * w <= 8.0:
                r_tip = rmax
        # No other branch all the way down: the far end of an unbranched vessel.
        base = comp_shell[junction] if junction is not None else 0
        length = float(comp_shell[leaf] - base) * w
        if length < max(min_branch_mm, min_branch_radii * rmax):
            continue
        # Leaves that reach the same branch are one end (the sinuses of a closed aortic root, a
        # coronary stub on it): keep the one that widens fastest, i.e. the vessel's own end.
        key = (round(r_tip / sk.spacing), comp_shell[leaf])
        if c not in best or key > best[c][3]:
            members = order[starts[leaf] : starts[leaf + 1]]
            best[c] = (leaf, int(members[np.argmax(d[members])]), length, key)
    sk.ends = [first] + [b[1] for b in best.values()]
    sk.branch_length = [float("inf")] + [b[2] for b in best.values()]
    return sk
