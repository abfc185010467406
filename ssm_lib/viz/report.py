"""The one-page HTML report of a patient placed in a model (``ssm project``)."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np


def _png_data(img: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _fig_data(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def shapes_image(x: np.ndarray, mean: np.ndarray, recon: np.ndarray, faces, n_modes: int):
    """The patient, the model's mean and the patient's reconstruction from ``n_modes`` modes
    (parent grid rows), side by side, along the normal of the patient's arch plane; the
    reconstruction coloured by its distance to the patient (mm)."""
    from ssm_lib.viz.render import _dense_mesh, arch_view, cohort_camera, render_panels

    n = int(np.asarray(faces).max()) + 1
    meshes = [_dense_mesh(v[:n], faces) for v in (x, mean, recon)]
    meshes[2].point_data["distance"] = np.linalg.norm(recon[:n, :3] - x[:n, :3], axis=1)
    cam = cohort_camera([m.points for m in meshes], arch_view(x[:n, :3]))
    grey = {"color": "lightgray", "smooth_shading": True}
    panels = [
        {"items": [(meshes[0], grey)], "title": "the patient"},
        {
            "items": [(meshes[1], {"color": "lightsteelblue", "smooth_shading": True})],
            "title": "the model's mean",
        },
        {
            "items": [
                (
                    meshes[2],
                    {
                        "scalars": "distance",
                        "cmap": "viridis",
                        "clim": (0.0, max(1.0, float(np.percentile(meshes[2]["distance"], 99)))),
                        "smooth_shading": True,
                        "scalar_bar_args": {
                            "title": "distance to the patient (mm)",
                            "color": "black",
                        },
                    },
                )
            ],
            "title": f"its reconstruction, {n_modes} modes",
        },
    ]
    return render_panels(panels, panel_size=(420, 520), camera=cam)


def z_chart(pl, max_modes: int = 10):
    """A bar chart of the z-scores of the first modes, with the 99 % band of each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    k = min(max_modes, len(pl.z))
    fig, ax = plt.subplots(figsize=(6.5, 3.0))
    colours = ["#d62728" if i < pl.n_modes else "#9e9e9e" for i in range(k)]
    ax.bar(np.arange(1, k + 1), pl.z[:k], color=colours)
    lim = norm.ppf(0.995)
    ax.axhspan(-lim, lim, color="#1f77b4", alpha=0.08, label="99 % of the cohort's distribution")
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xticks(np.arange(1, k + 1))
    ax.set_xlabel("mode (red: in the Mahalanobis distance)")
    ax.set_ylabel("z-score (sd)")
    ax.legend(loc="upper right", fontsize=8)
    return fig


def placement_report(pl, ctx, x: np.ndarray, info: dict, path, metrics=None) -> Path:
    """Write the report of placement ``pl`` (:class:`ssm_lib.pipeline.project.Placement`) of the
    shape ``x`` in the model of ``ctx`` to ``path``. ``metrics``: optional rows of (name, the
    patient's value, the cohort's min, median, max, unit)."""
    faces = ctx.faces if len(ctx.faces) else None
    recon = ctx.model.inverse_transform(pl.scores[: pl.n_modes])
    parts = [
        "<!doctype html><meta charset='utf-8'>",
        f"<title>{html.escape(pl.sample)} in model {html.escape(ctx.pca_id)}</title>",
        "<style>body{font-family:sans-serif;max-width:1300px;margin:auto}"
        "table{border-collapse:collapse}td,th{padding:2px 10px;text-align:right}"
        ".out{color:#b00;font-weight:bold}</style>",
        f"<h1>{html.escape(pl.sample)} placed in the model pca/{html.escape(ctx.pca_id)}</h1>",
        f"<p>A model of {len(ctx.sample_ids)} samples. Mahalanobis distance over "
        f"{pl.n_modes} modes: <b>{pl.mahalanobis:.2f}</b> (chi-square percentile "
        f"{pl.chi2_percentile:.1f}). Reconstruction error: {pl.errors[0]:.2f} mm from the "
        f"mean, {pl.errors[pl.n_modes]:.2f} mm with {pl.n_modes} modes, {pl.errors[-1]:.2f} mm "
        f"with all {len(pl.errors) - 1}.</p>",
        (
            f"<p class='out'>Outside the cohort: {html.escape('; '.join(pl.outside))}</p>"
            if pl.outside
            else "<p>Within the cohort (below the 99th percentile).</p>"
        ),
    ]
    if faces is not None:
        img = shapes_image(x, ctx.model.mean_, recon, faces, pl.n_modes)
        parts.append(
            f"<img alt='the patient, the mean and the reconstruction' src='{_png_data(img)}' width='100%'>"
        )
    parts.append(f"<h2>z-scores</h2><img alt='z-scores per mode' src='{_fig_data(z_chart(pl))}'>")
    rows = "".join(
        f"<tr><td>PC {i + 1}</td><td>{pl.scores[i]:.2f}</td><td>{pl.z[i]:.2f}</td>"
        f"<td>{pl.percentile[i]:.1f}</td></tr>"
        for i in range(min(10, len(pl.scores)))
    )
    parts.append(
        "<table><tr><th>mode</th><th>score (mm)</th><th>z-score</th><th>percentile</th></tr>"
        f"{rows}</table>"
    )
    if metrics:
        mrows = "".join(
            f"<tr><td style='text-align:left'>{html.escape(n)}</td>"
            f"<td{' class=out' if not lo <= v <= hi else ''}>{v:.4g}</td>"
            f"<td>{lo:.4g}</td><td>{med:.4g}</td><td>{hi:.4g}</td><td>{html.escape(u)}</td></tr>"
            for n, v, lo, med, hi, u in metrics
        )
        parts.append(
            "<h2>Morphometrics against the cohort</h2><p>The patient in its own mm beside the "
            "model cohort's samples (red: outside their range).</p><table><tr><th>metric</th>"
            f"<th>patient</th><th>cohort min</th><th>median</th><th>max</th><th></th></tr>{mrows}"
            "</table>"
        )
    if info.get("notes"):
        parts.append(
            "<h2>Notes of the stages</h2><ul>"
            + "".join(f"<li>{html.escape(str(n))}</li>" for n in info["notes"])
            + "</ul>"
        )
    path = Path(path)
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
