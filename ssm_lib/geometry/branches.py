"""Branch mapping (stage 03): each ostium loop onto the parent's vertices, ordered, with (xi, eta).

The loops were cut on the parent with holes; the (xi, eta) map lives on the filled parent. Each
loop point goes to its nearest vertex of the filled parent (the same point when the stage-01 cut
made both, a near one for a user's own meshes), repeated vertices are dropped, and the loop is
oriented counter-clockwise in the (xi, eta) plane (unwrapped across the seam), so every loop of
every sample runs the same way.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ssm_lib.errors import SampleError

MAX_MAPPING_MM = 1.0  # a loop point farther than this from the parent is not on it


def unwrap_loop_xi(xi: np.ndarray) -> np.ndarray:
    """A closed loop's xi made continuous (consecutive steps within pi), starting in
    [-pi, pi)."""
    return xi[0] + np.concatenate([[0.0], np.cumsum(np.angle(np.exp(1j * np.diff(xi))))])


def map_loop(sample: str, branch: str, loop_points: np.ndarray, parent, xi, eta):
    """(vertex ids into ``parent`` (m,), distances (m,) mm) of one loop, ordered and oriented."""
    d, ids = cKDTree(np.asarray(parent.points)).query(loop_points)
    if d.max() > MAX_MAPPING_MM:
        raise SampleError(
            sample,
            f"the {branch} loop lies up to {d.max():.2f} mm off the parent",
            "give a parent and parent with holes of the same wall",
        )
    keep = np.ones(len(ids), bool)
    keep[1:] = ids[1:] != ids[:-1]
    keep[-1] &= ids[-1] != ids[0] or len(ids) == 1
    ids, d = ids[keep], d[keep]
    if len(ids) < 3:
        raise SampleError(
            sample,
            f"the {branch} loop has fewer than 3 vertices",
            "check the ostium cut of stage parent",
        )
    u = unwrap_loop_xi(xi[ids])
    if abs(u[-1] + np.angle(np.exp(1j * (xi[ids[0]] - xi[ids[-1]]))) - u[0]) > 1e-6:
        raise SampleError(
            sample,
            f"the {branch} loop winds around the vessel",
            "an ostium must not encircle the parent; check stage parent",
        )
    v = eta[ids]
    area = 0.5 * np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v)
    if area < 0:
        ids, d = ids[::-1], d[::-1]
    return ids, d
