"""Stage 12 figures: every thesis figure from the fixture datasets (a cohort of 8 bent tubes),
its declared size, non-empty content, the index page and the skip notes; plus the geometric
helpers with closed-form answers."""

from __future__ import annotations

import re

import numpy as np
import pytest
from figure_fixtures import centerline, cohort_inputs, grid, surface_points

from ssm_lib.geometry.centerline import mesh_centerline_length
from ssm_lib.viz import figures, render
from ssm_lib.viz.explorer import model_arrays, model_shape

ENTRY_IDS = {
    "cohort": "k0a0",
    "parent": "t0a0",
    "holes": "t0a0",
    "centerlines": "t0a0",
    "stability": "m0a7",
    "correlation": "x0a9",
    "parameterize": "p0a1",
    "branches": "b0a2",
    "scale": "s0a3",
    "gsdf": "g0a4",
    "remesh": "r0a5",
    "align": "a0a6",
    "pca": "m0a7",
    "evaluation": "m0a7",
    "reconstruct": "c0a8",
}


@pytest.fixture(scope="module")
def inputs():
    return cohort_inputs()


@pytest.fixture(scope="module")
def written(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("figures")
    records = figures.write_figures(inputs, out, ENTRY_IDS)
    index = figures.write_index(records, out)
    return out, records, index


def _png(path):
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


@pytest.mark.slow
def test_every_figure_is_made_with_its_declared_size(written):
    """Each figure of the thesis list is written as a PNG of exactly its declared pixel size,
    and is not blank: several colours, and at least 3 % of pixels differ from the background."""
    out, records, _ = written
    by_id = {r["id"]: r for r in records}
    expected = [
        "fig3_1",
        "fig3_2",
        "fig3_3",
        "fig3_6",
        "fig3_8",
        "fig3_4",
        "fig3_5",
        "fig3_9",
        "fig3_10",
        "fig3_14",
        "fig3_15",
        "fig3_16",
        "fig3_17",
        "fig3_18",
        "fig3_19",
        "fig3_20",
        "fig3_21",
        "fig3_22",
        "fig3_23",
        "fig3_26",
        "fig3_27",
        "fig3_28",
        "fig3_29",
        "fig3_30",
        "fig3_31",
        "fig3_32",
        "fig3_33",
        "fig3_34",
        "fig3_35",
        "stability",
        "metrics_modes",
    ]
    assert set(expected) <= set(by_id)
    # the fixture's model is the thesis's (no vessel rows): the whole-aorta figure says so
    assert "has no weight" in by_id.pop("whole_modes")["skipped"]
    assert "has no weight" in by_id.pop("whole_reconstructions")["skipped"]
    for fid, rec in by_id.items():
        assert rec["skipped"] == "", (fid, rec["skipped"])
        png = out / f"{fid}.png"
        assert png.name in rec["files"]
        img = _png(png)
        assert (img.shape[1], img.shape[0]) == tuple(rec["size"]), fid
        assert "size_written" not in rec
        rgb = img.astype(np.int32)
        packed = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
        assert len(np.unique(packed)) > 20, f"{fid} has too few colours"
        background = np.all(img == img[0, 0], axis=-1)
        assert 1 - background.mean() > 0.03, f"{fid} is almost empty"


@pytest.mark.slow
def test_records_name_inputs_and_entry_ids(written):
    """Each record lists the inputs it was made from and their registry entry ids."""
    _, records, _ = written
    by_id = {r["id"]: r for r in records}
    assert by_id["fig3_19"]["inputs"] == ["gsdf"]
    assert by_id["fig3_19"]["entries"] == {"gsdf": "g0a4"}
    assert by_id["fig3_10"]["inputs"] == ["branches", "scale"]
    assert by_id["fig3_32"]["inputs"] == ["reconstruct", "pca", "align"]
    assert by_id["fig3_32"]["entries"]["reconstruct"] == "c0a8"
    for r in records:
        assert set(r["entries"]) == set(r["inputs"])


@pytest.mark.slow
def test_interactive_versions_are_plotly_pages(written):
    """The HTML figures reference the plotly.min.js written once beside them (works offline);
    those that draw the same surface (Figs. 3.14, 3.17, 3.19: the gsdf stage's first sample)
    open the one page that carries it, at themselves."""
    out, records, _ = written
    htmls = [f for r in records for f in r["files"] if f.endswith(".html")]
    assert {"fig3_4.html", "fig3_19.html", "fig3_26.html", "fig3_34.html"} <= set(htmls)
    assert (out / "plotly.min.js").stat().st_size > 1_000_000
    by_id = {r["id"]: r for r in records}
    assert by_id["fig3_14"]["shared_html"] == by_id["fig3_19"]["shared_html"]
    for r in records:
        for f in (f for f in r["files"] if f.endswith(".html")):
            text = (out / f).read_text()
            if "shared_html" in r:
                assert f'url={r["shared_html"]}#{r["id"]}"' in text, f
                text = (out / r["shared_html"]).read_text()
                assert "Plotly.react" in text and f'"{r["id"]}"' in text
            else:
                assert "Plotly.newPlot" in text, f
            assert 'src="plotly.min.js"' in text, f


def test_figures_of_one_surface_share_a_page_that_carries_it_once(tmp_path):
    """Figures drawing Mesh3d surfaces of the same triangles share one page: each of their
    arrays of points and triangles once, and each figure put together again (its first trace
    with its arrays) is the figure's own plotly JSON; a figure of other triangles gets its own
    plotly page."""
    import json

    import plotly.graph_objects as go
    import plotly.io as pio

    from ssm_lib.viz.figures import _write_html

    rng = np.random.default_rng(2)
    p = rng.normal(size=(500, 3)).astype(np.float32)
    f = rng.integers(0, 500, (900, 3)).astype(np.uint16)

    def surface(points, field, title):
        mesh = go.Mesh3d(
            x=points[:, 0], y=points[:, 1], z=points[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2],
            intensity=field,
        )  # fmt: skip
        return go.Figure([mesh, go.Scatter3d(x=[0, 1], y=[0, 1], z=[0, 1])], {"title": title})

    fields = rng.random((4, 500)).astype(np.float32)
    figs = {
        "a": surface(p, fields[0], "A"),
        "b": surface(p, fields[1], "B"),
        "c": surface(p + 1, fields[2], "C"),  # the same triangles, moved: shares i, j, k
    }
    other = rng.integers(0, 500, (900, 3)).astype(np.uint16)
    figs["d"] = go.Figure(
        [go.Mesh3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], i=other[:, 0], j=other[:, 1], k=other[:, 2])]
    )
    records = {k: {"id": k, "title": k.upper(), "files": []} for k in figs}
    _write_html(tmp_path, [(records[k], fig) for k, fig in figs.items()])
    page = records["a"]["shared_html"]
    assert records["b"]["shared_html"] == records["c"]["shared_html"] == page
    assert "shared_html" not in records["d"]
    text = (tmp_path / page).read_text()
    blob = text.split('id="figures">', 1)[1].split("</script>", 1)[0]
    carried = json.loads(blob.replace("<\\/", "</"))
    assert carried["order"] == ["a", "b", "c"]
    for k in ("a", "b", "c"):
        data = carried["figures"][k]["data"]
        data[0] = {f: carried["pool"][v["pool"]] if "pool" in v else v for f, v in data[0].items()}
        assert data == json.loads(pio.to_json(figs[k], validate=False))["data"]
        assert f"url={page}#{k}" in (tmp_path / f"{k}.html").read_text()
    assert len(carried["pool"]) == 9  # a's and b's x, y, z, c's own, and i, j, k: once each
    for array in carried["pool"].values():
        assert text.count(array["bdata"]) == 1
    assert "Plotly.newPlot" in (tmp_path / "d.html").read_text()
    assert (tmp_path / "plotly.min.js").stat().st_size > 1_000_000
    # the same figures written again give the same bytes (no random div id)
    again = tmp_path / "again"
    again.mkdir()
    _write_html(
        again, [({"id": k, "title": k.upper(), "files": []}, fig) for k, fig in figs.items()]
    )
    for name in ["d.html", page, *(f"{k}.html" for k in "abc")]:
        assert (again / name).read_bytes() == (tmp_path / name).read_bytes(), name


@pytest.mark.slow
def test_index_links_every_file_and_entry(written):
    """index.html links every written file (images and HTML) and names the entry ids."""
    out, records, index = written
    text = index.read_text()
    links = set(re.findall(r"(?:src|href)='([^']+)'", text))
    files = {f for r in records for f in r["files"]}
    assert files <= links
    for f in links:
        assert (out / f).is_file(), f
    for r in records:
        if r["skipped"]:  # listed with its reason (whole_modes: the fixture has no vessels)
            assert f"<b>{r['id']}</b>" in text
            continue
        assert f"id='{r['id']}'" in text
        for eid in r["entries"].values():
            assert eid in text


@pytest.mark.slow
def test_missing_inputs_skip_with_a_note(inputs, tmp_path):
    """Without the reconstruction and gsdf datasets those figures are skipped, each with the
    reason in its record and in the index; the others are still made."""
    some = {k: v for k, v in inputs.items() if k not in ("reconstruct", "gsdf")}
    recs = figures.write_figures(some, tmp_path, figures=["fig3_19", "fig3_32", "fig3_26"])
    by_id = {r["id"]: r for r in recs}
    assert "reconstruct" in by_id["fig3_32"]["skipped"] and not by_id["fig3_32"]["files"]
    assert "gsdf" in by_id["fig3_19"]["skipped"]
    assert by_id["fig3_26"]["skipped"] == "" and (tmp_path / "fig3_26.png").is_file()
    text = figures.write_index(recs, tmp_path).read_text()
    assert "Skipped" in text and "fig3_32" in text and "no &#x27;reconstruct&#x27;" in text


@pytest.mark.slow
def test_a_stage_without_the_field_is_skipped(inputs, tmp_path):
    """A mesh dataset lacking the GDF field skips the GDF figures rather than crashing."""
    no_gdf = dict(inputs, gsdf=inputs["gsdf"].drop_vars("gdf"))
    recs = figures.write_figures(no_gdf, tmp_path, figures=["fig3_14", "fig3_19"])
    by_id = {r["id"]: r for r in recs}
    assert "gdf" in by_id["fig3_14"]["skipped"]
    assert by_id["fig3_19"]["skipped"] == ""


# --------------------------------------------------------------------------- helpers
def test_model_shape_convention(inputs):
    """c sd on mode k is mean + c sqrt(var_k) comp_k / w; all of a sample's scores give back the
    aligned sample exactly (the fixture keeps n-1 modes of n samples: a full basis)."""
    model = inputs["pca"]
    a = model_arrays(model)
    got = model_shape(model, [0.0, 1.5])
    want = a["mean"] + 1.5 * np.sqrt(a["variance"][1]) * a["components"][1] / a["weight"]
    np.testing.assert_allclose(got, want, atol=1e-9)
    aligned = inputs["align"]["shape"].transpose("sample", "vertex", "feature").values
    for i in range(aligned.shape[0]):
        np.testing.assert_allclose(model_shape(a, scores=a["scores"][i]), aligned[i], atol=1e-8)


def test_centerline_length_of_a_bent_tube():
    """The eta-binned centroid estimate of a tube's centerline length matches the arch's
    closed-form length (straight 40 + half circle pi * 30 + straight 80 mm) within 0.5 %."""
    import pyvista as pv

    p = {"R": 30.0, "r": 10.0, "asc": 40.0, "desc": 80.0}
    xi, eta, faces = grid(48, 200)
    mesh = pv.PolyData.from_regular_faces(surface_points(p, xi, eta), faces)
    mesh.point_data["eta"] = eta
    length, cen = mesh_centerline_length(mesh)
    exact = centerline(p, np.zeros(1))[2]
    assert exact == pytest.approx(120 + 30 * np.pi)
    assert length == pytest.approx(exact, rel=5e-3)
    assert cen.shape[1] == 3


def test_cohort_camera_frames_every_sample(inputs):
    """Every vertex of every sample lies inside the shared camera's 30-degree view cone."""
    d = inputs["remesh"]["shape"].values
    pts = [d[i, :, :3] for i in range(d.shape[0])]
    pos, focal, up = (np.asarray(v) for v in render.cohort_camera(pts))
    axis = (focal - pos) / np.linalg.norm(focal - pos)
    allp = np.concatenate(pts)
    cos = (allp - pos) @ axis / np.linalg.norm(allp - pos, axis=1)
    assert np.degrees(np.arccos(cos.min())) < 15.0
    assert abs(up @ axis) < 0.5  # the up vector is not along the view direction


def test_grid_index_recovers_rows_in_any_vertex_order():
    """grid_index sorts a shuffled tensor grid back into rows of constant eta and increasing xi,
    and refuses vertices that are not a tensor grid."""
    xi, eta, _ = grid(7, 5)
    perm = np.random.default_rng(1).permutation(len(xi))
    g = render.grid_index(xi[perm], eta[perm], 7, 5)
    assert g.shape == (5, 7)
    assert np.all(np.ptp(eta[perm][g], axis=1) == 0)
    assert np.all(np.diff(xi[perm][g], axis=1) > 0)
    with pytest.raises(ValueError):
        render.grid_index(xi[:-1], eta[:-1], 7, 5)


def test_plane_triangulation_covers_the_periodic_domain():
    """With the seam triangles moved across xi = pi, the (xi, eta) triangles tile the whole
    domain: their areas add up to 2 pi x 1, and no triangle is wider than pi."""
    xi, eta, faces = grid(16, 9)
    tri, src = render._plane_triangles(xi, eta, faces)
    x, y = tri.x[tri.triangles], tri.y[tri.triangles]
    area = 0.5 * np.abs(
        (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    )
    assert area.sum() == pytest.approx(2 * np.pi)
    assert np.ptp(x, axis=1).max() < np.pi
    np.testing.assert_array_equal(tri.y, eta[src])


def _whole_model(n_samples: int = 4):
    """The tube cohort with three straight vessels as stage 11 gets it: (its pca dataset, the
    model, the aligned cohort as Dense, the model's shapes, the sample ids)."""
    from figure_fixtures import whole_inputs

    from ssm_lib.io.dataset import Dense
    from ssm_lib.pipeline.steps.pca import Shapes
    from ssm_lib.shape.model import ShapeModel

    w = whole_inputs(n_samples=n_samples)
    model_ds = w["pca"]
    model = ShapeModel.from_dataset(model_ds)
    npar = model.n_parent_
    ids = [str(s) for s in model_ds["sample"].values]
    dense = Dense(
        w["shapes"][:, :npar], ids, ["x", "y", "z", "gsdf"], {}, model_ds["grid_faces"].values, {}
    )
    shapes = Shapes(w["shapes"], ids, npar, ["BCA", "LCCA", "LSA"], model_ds.attrs["vessel_k"], {})
    return model_ds, model, dense, shapes, ids


def test_whole_reconstructions_draw_each_sample_whole(tmp_path):
    """A whole-aorta model's reconstructions (the tube cohort with three straight vessels): the
    figure is made at its declared size, one panel per sample with its name."""
    from ssm_lib.pipeline.steps.reconstruct import reconstruction_dataset

    model_ds, model, dense, shapes, _ = _whole_model()
    recon = reconstruction_dataset(model, dense, [model.n_components_], shapes)  # no shapes
    records = figures.write_figures(
        {"pca": model_ds, "reconstruct": recon}, tmp_path, figures=["whole_reconstructions"]
    )
    assert records[0]["skipped"] == ""
    img = _png(tmp_path / "whole_reconstructions.png")
    assert (img.shape[1], img.shape[0]) == (1600, 1600)
    assert (img < 250).any(axis=-1).mean() > 0.01  # something is drawn


def test_whole_reconstructions_from_the_model_are_the_stored_ones():
    """By default stage 11 stores no shapes, only the mode counts to draw: the whole-aorta
    figure then rebuilds each training sample from the model's scores, and those rows (parent
    and head vessels) equal the float64 reconstruction from all modes to 1e-9 mm, and the
    stored float32 ones to their 2**-10 mm rounding."""
    from ssm_lib.pipeline.steps.reconstruct import reconstruction_dataset
    from ssm_lib.viz.fig_model import _whole_rebuilt

    model_ds, model, dense, shapes, ids = _whole_model()
    k = model.n_components_
    bare = reconstruction_dataset(model, dense, [1, k], shapes)
    assert "reconstruction" not in bare and "vessel_reconstruction" not in bare
    assert list(bare["kept_modes"].values) == [1, k]
    stored = reconstruction_dataset(model, dense, [1, k], shapes, shape_samples=-1)
    rebuilt = dict(_whole_rebuilt(model_ds, bare, 16))
    kept = dict(_whole_rebuilt(model_ds, stored, 16))
    assert list(rebuilt) == list(kept) == ids
    exact = model.reconstruct(shapes.X, k)
    for i, sid in enumerate(ids):
        np.testing.assert_allclose(rebuilt[sid], exact[i], atol=1e-9)
        np.testing.assert_allclose(kept[sid], exact[i], atol=2**-10)


def test_reconstructions_stored_for_the_first_samples_only_and_the_rest_from_the_scores():
    """Stage 11 keeps every sample's errors but the shapes of its first shape_samples only
    (float32, to 2**-10 mm): the figures' shape of a stored sample and of one rebuilt from the
    model's scores agree with the float64 reconstruction within that rounding (half a step,
    0.5 um, and float32's: 1e-3 mm)."""
    from ssm_lib.pipeline.steps.reconstruct import reconstruction_dataset
    from ssm_lib.viz.fig_model import _recon_shapes

    model_ds, model, dense, shapes, ids = _whole_model()
    npar = model.n_parent_
    k = model.n_components_
    recon = reconstruction_dataset(model, dense, [1, k], shapes, shape_samples=2)
    assert recon.sizes["sample"] == 4 and list(recon["shape_sample"].values) == ids[:2]
    assert recon["reconstruction"].dtype == np.float32
    for i in (0, 3):  # stored, and rebuilt from the scores
        got = _recon_shapes(recon, model_ds, ids[i], [1, k])
        for n in (1, k):
            exact = model.reconstruct(shapes.X[i : i + 1], n)[0, :npar]
            np.testing.assert_allclose(got[n], exact, atol=1e-3)


def test_the_parametric_plane_draws_edges_only_where_they_can_be_seen():
    """Fig. 3.5: a mesh whose triangles are a few pixels wide in the strip would be a grey
    moire: the strip is drawn without edges, with an inset that magnifies it round the filled
    holes (the patches other than the commonest) until the triangles are EDGE_PIXELS wide; a
    coarse mesh is drawn with its edges and no inset."""
    import pyvista as pv

    from ssm_lib.io.dataset import meshes_to_dataset
    from ssm_lib.viz.fig_samples import EDGE_PIXELS, fig_parametric_plane

    def strip(n_xi, n_eta):
        grid = pv.Plane(
            center=(0, 0.5, 0), i_size=2 * np.pi * 0.999, j_size=0.999,
            i_resolution=n_xi, j_resolution=n_eta,
        ).triangulate()  # fmt: skip
        grid.point_data["xi"], grid.point_data["eta"] = grid.points[:, 0], grid.points[:, 1]
        hole = (np.abs(grid.points[:, 0] - 1.0) < 0.2) & (np.abs(grid.points[:, 1] - 0.3) < 0.05)
        grid.point_data["patch"] = hole.astype(float)
        return meshes_to_dataset({"s": grid})

    def edged(ax):
        return bool(np.allclose(ax.collections[0].get_linewidths(), 0.2))

    fine = fig_parametric_plane(strip(300, 120)).png  # 72,000 triangles
    main, _, inset = fine.axes
    assert not edged(main) and edged(inset)
    x0, x1 = inset.get_xlim()
    y0, y1 = inset.get_ylim()
    assert x0 < 1.0 < x1 and y0 < 0.3 < y1  # round the hole
    # magnified EDGE_PIXELS over a triangle's width: 2 pi / 300 rad spans that many pixels
    px_per_rad = (
        fine.axes[2].get_position().width * fine.get_size_inches()[0] * fine.dpi / (x1 - x0)
    )
    assert 2 * np.pi / 300 * px_per_rad >= 0.6 * EDGE_PIXELS  # measured 9.3 (2.8 unmagnified)
    coarse = fig_parametric_plane(strip(20, 10)).png
    assert len(coarse.axes) == 2 and edged(coarse.axes[0])  # the strip and its colour bar
