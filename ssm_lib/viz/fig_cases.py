"""The picture of a CFD case: its capped surface coloured by face label (CellEntityIds), from the
front, below and above, with a legend naming each face and its boundary condition."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ssm_lib.viz.render import cohort_camera, render_panels

#: the two views: the flat caps of the root and the descending aorta face down, those of the
#: head vessels up
BELOW = ((0.35, 1.0, -1.1), (0.0, 0.0, 1.0))
ABOVE = ((0.35, 1.0, 1.1), (0.0, 0.0, 1.0))

#: face colours: wall grey, inlet black, then the outlets
FACE_COLOURS = ("#c8c8c8", "#222222", "#ff7f0e", "#d62728", "#2ca02c", "#1f77b4", "#9467bd")


def case_picture(surface, faces: Sequence[dict], title: str = "", panel_size=(520, 620)):
    """An RGB image (H, W, 3) of a capped surface (``CellEntityIds``) with a legend line per
    face (``faces``: ``case.json``'s entries, with ``id``, ``name`` and ``kind``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = np.asarray(surface.cell_data["CellEntityIds"])
    items = []
    for k, f in enumerate(faces):
        part = surface.extract_cells(np.flatnonzero(ids == f["id"]))
        items.append((part, {"color": FACE_COLOURS[k % len(FACE_COLOURS)], "smooth_shading": True}))
    panels = [
        {"items": items, "camera": cohort_camera([surface.points], view=view), "title": t}
        for view, t in (
            (BELOW, "below: inlet, descending"),
            (ABOVE, "above: head vessels"),
        )
    ]
    img = render_panels(panels, panel_size=panel_size)
    fig, ax = plt.subplots(figsize=(img.shape[1] / 100, img.shape[0] / 100 + 0.9), dpi=100)
    ax.imshow(img)
    ax.axis("off")
    handles = [
        plt.Line2D([], [], marker="s", ls="", ms=10, color=FACE_COLOURS[k % len(FACE_COLOURS)])
        for k in range(len(faces))
    ]
    labels = [f"{f['id']} {f['name']} ({f['kind']})" for f in faces]
    ax.legend(
        handles,
        labels,
        loc="lower center",
        ncol=min(4, len(faces)),
        frameon=False,
        bbox_to_anchor=(0.5, -0.12),
        fontsize=9,
    )
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.canvas.draw()
    out = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return out
