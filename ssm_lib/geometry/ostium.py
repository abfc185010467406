"""An ostium boundary loop: where a branch leaves the parent, as an ordered loop of mesh vertices."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class OstiumLoop(NamedTuple):
    """One ostium boundary loop of one sample.

    ``vertices``: int array of shape (n,), vertex indices into that sample's mesh (the mesh the
    loop was cut from), in loop order. ``points``: optional float array of shape (n, 3) in mm.
    """

    sample: str
    branch: str
    vertices: np.ndarray
    points: np.ndarray | None = None

    @property
    def point_ids(self) -> np.ndarray:
        """``vertices`` under the name the parent stage's OstiumLoop had before the two were
        merged; notebooks/01_parent still reads it (its jupytext conversion can move to
        ``vertices``, then this alias goes)."""
        return self.vertices
