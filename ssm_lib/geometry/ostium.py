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
