"""Centerline-length scaling (stage 04): every sample scaled isotropically to one length.

The factor of a sample is ``target / length`` with ``length`` its parent centerline's length and
``target`` the cohort's mean length (or a length given as a parameter), about the centroid of its
centerline; (xi, eta) do not change, lengths and the GSDF that follows are then comparable.
"""

from __future__ import annotations

import numpy as np


def scale_factors(lengths: dict[str, float], length_mm: float = 0.0) -> tuple[dict, float]:
    """({sample: factor}, target length mm)."""
    if not lengths:
        return {}, 0.0
    target = float(length_mm) if length_mm > 0 else float(np.mean(list(lengths.values())))
    return {sid: target / L for sid, L in lengths.items()}, target


def scale_mesh(mesh, factor: float, origin: np.ndarray):
    """A copy of ``mesh`` scaled by ``factor`` about ``origin`` (point fields kept)."""
    out = mesh.copy()
    out.points = origin + factor * (np.asarray(mesh.points) - origin)
    return out
