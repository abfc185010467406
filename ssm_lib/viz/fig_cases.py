"""The picture of a CFD case: its capped surface coloured by face label (CellEntityIds), from the
front, below and above, with a legend naming each face and its boundary condition."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ssm_lib.viz.render import cohort_camera, render_panels


def _by_direction(caps: Sequence[dict], cos_limit: float = 0.3) -> list[list[dict]]:
    """The caps in groups that face about the same way (outward normals within about 70
    degrees of the group's first): one view per group sees all its caps (an aorta's root and
    descending caps face down, its head vessels' up)."""
    groups: list[list[dict]] = []
    for f in caps:
        n = np.asarray(f["normal"])
        for g in groups:
            if n @ np.asarray(g[0]["normal"]) > cos_limit:
                g.append(f)
                break
        else:
            groups.append([f])
    return groups


def _facing(group: Sequence[dict], caps: Sequence[dict]):
    """A view that looks at the caps of ``group``: from the side their outward normals point to
    (their sum, tilted a little so the wall shows), up along the line from these caps' centroid
    to the other caps' (whatever frame the model is in)."""
    d = np.sum([np.asarray(f["normal"]) for f in group], axis=0)
    d = d / (np.linalg.norm(d) or 1.0)
    here = np.mean([f["center_mm"] for f in group], axis=0)
    rest = [f["center_mm"] for f in caps if f not in group]
    up = (np.mean(rest, axis=0) - here) if rest else np.array([0.0, 0.0, 1.0])
    up = up - (up @ d) * d
    if np.linalg.norm(up) < 1e-9:
        up = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    up /= np.linalg.norm(up)
    side = np.cross(d, up)
    return (tuple(d + 0.35 * side), tuple(up))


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
    caps = [f for f in faces if f["kind"] != "wall"]
    panels = [
        {
            "items": items,
            "camera": cohort_camera([surface.points], view=_facing(group, caps)),
            "title": ", ".join(f["name"] for f in group),
        }
        for group in _by_direction(caps)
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
