"""Test support for the figures and explorers: a small cohort of bent tubes built in code, with
every upstream dataset (stages 02 to 10) in the layouts of the data contracts.

Each sample is a tube of radius ``r`` (mm) around a planar arch (a straight ascending part, a
half-circle of radius ``R``, a straight descending part); its (xi, eta) map is exact (eta = arc
length / length, xi = angle in a parallel-transported frame). Three circular "ostia" of radius
``rho`` (mm) sit on the top of the arch; the GSDF is the flat-map distance to their centres minus
``rho`` (negative inside), which is what a geodesic distance is on a developable tube. The model is
PCA by numpy SVD over (x, y, z, w * gsdf), in the model convention of the contract.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from ssm_lib.io.dataset import (
    OstiumLoop,
    dense_to_dataset,
    meshes_to_dataset,
    ostium_loops_to_dataset,
)

BRANCHES = ("BCA", "LCCA", "LSA")
GSDF_WEIGHT = 0.5


def tube_params(n_samples: int = 8, seed: int = 0) -> list[dict]:
    """Per-sample geometry: arch radius R, tube radius r, straight lengths, ostium radii (mm)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_samples):
        out.append(
            {
                "sample": f"tube_{i:02d}",
                "R": 30.0 + 6.0 * rng.standard_normal(),
                "r": 12.0 + 1.5 * rng.standard_normal(),
                "asc": 40.0 + 8.0 * rng.standard_normal(),
                "desc": 80.0 + 10.0 * rng.standard_normal(),
                "rho": 6.5 + 1.5 * rng.random(3),
                "eta_c": np.array([0.34, 0.46, 0.58]) + 0.02 * rng.standard_normal(3),
                "xi_c": 0.9 + 0.15 * rng.standard_normal(3),
            }
        )
    return out


def centerline(p: dict, eta: np.ndarray):
    """Centerline points (n, 3), tangents and the in-plane normal of the arch at ``eta`` in
    [0, 1]; total length L (mm). The arch lies in the x-z plane (normal +y)."""
    asc, R, desc = p["asc"], p["R"], p["desc"]
    L = asc + np.pi * R + desc
    s = np.asarray(eta, float) * L
    c = np.zeros((len(s), 3))
    t = np.zeros((len(s), 3))
    a = s < asc
    c[a] = np.c_[np.zeros(a.sum()), np.zeros(a.sum()), s[a]]
    t[a] = (0, 0, 1)
    b = (s >= asc) & (s < asc + np.pi * R)
    th = (s[b] - asc) / R
    c[b] = np.c_[R * (1 - np.cos(th)), np.zeros(b.sum()), asc + R * np.sin(th)]
    t[b] = np.c_[np.sin(th), np.zeros(b.sum()), np.cos(th)]
    d = s >= asc + np.pi * R
    c[d] = np.c_[np.full(d.sum(), 2 * R), np.zeros(d.sum()), asc - (s[d] - asc - np.pi * R)]
    t[d] = (0, 0, -1)
    return c, t, L


def surface_points(p: dict, xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Points (n, 3) mm at parameters (xi, eta); the frame is (binormal +y, t x +y)."""
    c, t, _ = centerline(p, eta)
    b = np.array([0.0, 1.0, 0.0])
    n = np.cross(t, b)
    return c + p["r"] * (np.cos(xi)[:, None] * n + np.sin(xi)[:, None] * b)


def gsdf_values(p: dict, xi: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(gsdf mm, index of the nearest ostium) at (xi, eta)."""
    _, _, L = centerline(p, np.zeros(1))
    d = []
    for k in range(len(BRANCHES)):
        dxi = np.angle(np.exp(1j * (xi - p["xi_c"][k])))
        d.append(np.hypot(p["r"] * dxi, L * (eta - p["eta_c"][k])) - p["rho"][k])
    d = np.asarray(d)
    return d.min(axis=0), d.argmin(axis=0)


def grid(n_xi: int, n_eta: int):
    """(xi, eta, faces) of the periodic grid: vertex j * n_xi + i; faces (2 n_xi (n_eta-1), 3)."""
    xi = -np.pi + 2 * np.pi * np.arange(n_xi) / n_xi
    eta = np.linspace(0.0, 1.0, n_eta)
    XI, ETA = np.meshgrid(xi, eta)
    faces = []
    for j in range(n_eta - 1):
        for i in range(n_xi):
            a, b = j * n_xi + i, j * n_xi + (i + 1) % n_xi
            faces += [[a, b, b + n_xi], [a, b + n_xi, a + n_xi]]
    return XI.ravel(), ETA.ravel(), np.asarray(faces, dtype=np.int64)


def sample_mesh(p: dict, n_xi: int, n_eta: int):
    """A stage-05 mesh: xi, eta, patch, gdf, membership, gsdf point fields."""
    import pyvista as pv

    xi, eta, faces = grid(n_xi, n_eta)
    mesh = pv.PolyData.from_regular_faces(surface_points(p, xi, eta), faces)
    g, k = gsdf_values(p, xi, eta)
    mesh.point_data["xi"] = xi
    mesh.point_data["eta"] = eta
    mesh.point_data["patch"] = np.where(g < 0, k + 1, 0).astype(np.int8)
    mesh.point_data["gdf"] = np.abs(g)
    mesh.point_data["membership"] = np.sign(g).astype(np.int8)
    mesh.point_data["gsdf"] = g
    return mesh


def sample_loops(p: dict, mesh) -> list[OstiumLoop]:
    """Per ostium: the inside vertices with an outside neighbour, in angle order (a vertex loop
    of the mesh, as stage 03 maps them)."""
    xi, eta = mesh.point_data["xi"], mesh.point_data["eta"]
    _, _, L = centerline(p, np.zeros(1))
    f = np.asarray(mesh.faces).reshape(-1, 4)[:, 1:]
    edges = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    loops = []
    for k, name in enumerate(BRANCHES):
        dxi = np.angle(np.exp(1j * (xi - p["xi_c"][k])))
        u, v = p["r"] * dxi, L * (eta - p["eta_c"][k])
        inside = np.hypot(u, v) < p["rho"][k]
        cut = edges[inside[edges[:, 0]] != inside[edges[:, 1]]]
        verts = np.unique(cut[inside[cut]])
        verts = verts[np.argsort(np.arctan2(v[verts], u[verts]))]
        loops.append(
            OstiumLoop(p["sample"], name, verts.astype(np.int64), np.asarray(mesh.points[verts]))
        )
    return loops


def cohort_inputs(n_samples: int = 8, n_xi: int = 32, n_eta: int = 40, seed: int = 0) -> dict:
    """Every upstream dataset, keyed by stage name: parameterize, branches, scale, gsdf, remesh,
    align, pca (the model), evaluation, reconstruct."""
    params = tube_params(n_samples, seed)
    lengths = np.array([centerline(p, np.zeros(1))[2] for p in params])
    target = lengths.mean()
    # per-sample meshes: finer than the grid, and vertex counts that differ between samples
    meshes = {p["sample"]: sample_mesh(p, 64, 90 + i % 3) for i, p in enumerate(params)}
    loops = [lp for p in params for lp in sample_loops(p, meshes[p["sample"]])]
    param_fields = ("xi", "eta", "patch")
    param_meshes = {}
    for sid, m in meshes.items():
        c = m.copy()
        for n in list(c.point_data):
            if n not in param_fields:
                del c.point_data[n]
        param_meshes[sid] = c
    parameterize = meshes_to_dataset(param_meshes)
    branches = xr.merge([parameterize, ostium_loops_to_dataset(loops)])
    scaled = {}
    for p, (sid, m) in zip(params, param_meshes.items()):
        c = m.copy()
        c.points = c.points * (target / centerline(p, np.zeros(1))[2])
        scaled[sid] = c
    scale = xr.merge([meshes_to_dataset(scaled), ostium_loops_to_dataset(loops)])
    gs = {}
    for p, (sid, m) in zip(params, meshes.items()):
        c = m.copy()
        c.points = c.points * (target / centerline(p, np.zeros(1))[2])
        gs[sid] = c
    gsdf = xr.merge([meshes_to_dataset(gs), ostium_loops_to_dataset(loops)])

    xi, eta, faces = grid(n_xi, n_eta)
    shape = np.zeros((n_samples, n_xi * n_eta, 4))
    for i, p in enumerate(params):
        s = target / centerline(p, np.zeros(1))[2]
        shape[i, :, :3] = surface_points(p, xi, eta) * s
        shape[i, :, 3] = gsdf_values(p, xi, eta)[0] * s
    ids = [p["sample"] for p in params]
    attrs = {"n_xi": n_xi, "n_eta": n_eta}
    remesh = dense_to_dataset(
        shape, ids, coords={"xi": xi, "eta": eta}, grid_faces=faces, attrs=attrs
    )
    aligned = shape.copy()
    aligned[:, :, :3] -= aligned[:, :, :3].mean(axis=1, keepdims=True)
    align = dense_to_dataset(
        aligned, ids, coords={"xi": xi, "eta": eta}, grid_faces=faces, attrs=attrs
    )
    model = fit_model(aligned, ids, xi, eta, faces, GSDF_WEIGHT)
    return {
        **first_stage_inputs(params, param_meshes, loops, branches),
        **model_extras(model, aligned),
        "parameterize": parameterize,
        "branches": branches,
        "scale": scale,
        "gsdf": gsdf,
        "remesh": remesh,
        "align": align,
        "pca": model,
        "evaluation": evaluation(model),
        "reconstruct": reconstruction(model, aligned),
    }


def first_stage_inputs(params, meshes: dict, loops, with_loops: xr.Dataset) -> dict:
    """What the figures of stages 00-01 read: ``cohort`` (the meshes), ``parent`` (the same with
    their patch flags), ``holes`` (with the ostium loops) and ``centerlines`` (each tube's
    centerline with radius and landmarks at its first and last ostium)."""
    from ssm_lib.geometry.centerline import Centerline, arc_length
    from ssm_lib.geometry.parent import LANDMARKS
    from ssm_lib.io.dataset import centerlines_to_dataset

    bare = {}
    for sid, m in meshes.items():
        c = m.copy()
        c.clear_data()
        bare[sid] = c
    cls = {}
    for p in params:
        pts = centerline(p, np.linspace(0, 1, 200))[0]
        cls[p["sample"]] = Centerline(pts, np.full(len(pts), 10.0), arc_length(pts))
    ds = centerlines_to_dataset(cls).assign_coords(landmark=list(LANDMARKS))
    marks = np.full((len(cls), len(LANDMARKS), 3), np.nan)
    for i, c in enumerate(cls.values()):
        marks[i] = c.points[[0, 60, 120, -1]]
    ds["landmark_point"] = (("sample", "landmark", "xyz"), marks)
    return {
        "cohort": meshes_to_dataset(bare),
        "parent": meshes_to_dataset(meshes),
        "holes": with_loops,
        "centerlines": ds,
    }


def model_extras(model: xr.Dataset, aligned: np.ndarray) -> dict:
    """The model's ``stability`` (20 bootstrap refits) and a metric-by-mode ``correlation``
    of three made-up metrics (each a mode's score plus noise, so the heatmap has structure)."""
    from ssm_lib.pipeline.steps.metrics import mode_correlations
    from ssm_lib.shape.model import ShapeModel
    from ssm_lib.shape.stability import mode_stability, stability_dataset

    est = ShapeModel.from_dataset(model)
    st = stability_dataset(mode_stability(est, aligned, 4, n_boot=20, n_parallel=10), est)
    k = min(3, model.sizes["mode"])  # a cohort of 3 has 2 modes
    scores = model["scores"].values[:, :k]
    rng = np.random.default_rng(0)
    values = scores + rng.normal(scale=scores.std(axis=0), size=scores.shape)
    metrics = xr.Dataset(
        {"value": (("sample", "metric"), values)},
        coords={"sample": model["sample"].values, "metric": ["a_mm", "b_mm", "c"][:k]},
    )
    return {"stability": st, "correlation": mode_correlations(metrics, model, k)}


def fit_model(shape, ids, xi, eta, faces, gsdf_weight) -> xr.Dataset:
    """PCA by SVD in the contract's layout (k = n_samples - 1 modes)."""
    n, V, F = shape.shape
    w = np.array([1.0, 1.0, 1.0, gsdf_weight])
    X = (shape * w).reshape(n, -1)
    mu = X.mean(axis=0)
    U, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    k = n - 1
    var = S[:k] ** 2 / (n - 1)
    return xr.Dataset(
        {
            "mean": (("vertex", "feature"), (mu.reshape(V, F) / w), {"units": "mm"}),
            "components": (("mode", "vertex", "feature"), Vt[:k].reshape(k, V, F)),
            "explained_variance": (("mode",), var, {"units": "mm2"}),
            "explained_variance_ratio": (("mode",), var / (S**2 / (n - 1)).sum()),
            "singular_values": (("mode",), S[:k]),
            "scores": (("sample", "mode"), U[:, :k] * S[:k]),
            "feature_weight": (("feature",), w),
            "grid_faces": (("face", "corner"), faces.astype(np.int32)),
        },
        coords={
            "mode": np.arange(1, k + 1),
            "sample": np.array(ids, dtype=object),
            "feature": np.array(["x", "y", "z", "gsdf"], dtype=object),
            "xi": ("vertex", xi),
            "eta": ("vertex", eta),
        },
        attrs={"gsdf_weight": gsdf_weight, "n_samples": n},
    )


def model_reconstruct(model: xr.Dataset, n_modes: int) -> np.ndarray:
    """Every training sample from its first n modes: (n_sample, n_vertex, 4), unweighted mm."""
    w = model["feature_weight"].values
    comp = model["components"].values[:n_modes]
    sc = model["scores"].values[:, :n_modes]
    return (model["mean"].values * w + np.einsum("sk,kvf->svf", sc, comp)) / w


def reconstruction(model: xr.Dataset, shape: np.ndarray, keep=(1, 3, 7)) -> xr.Dataset:
    ns = model.sizes["mode"]
    n_modes = np.arange(1, ns + 1)
    recs = np.stack([model_reconstruct(model, n) for n in n_modes], axis=1)
    d = np.linalg.norm(recs[..., :3] - shape[:, None, :, :3], axis=-1)
    dg = np.abs(recs[..., 3] - shape[:, None, :, 3])
    near = np.abs(shape[:, None, :, 3]) < 2.0
    keep = [n for n in keep if n <= ns]
    return xr.Dataset(
        {
            "error_mean": (("sample", "n_modes"), d.mean(-1), {"units": "mm"}),
            "error_max": (("sample", "n_modes"), d.max(-1), {"units": "mm"}),
            "gsdf_error": (("sample", "n_modes"), dg.mean(-1), {"units": "mm"}),
            "ostium_error": (("sample", "n_modes"), np.where(near, dg, 0).max(-1), {"units": "mm"}),
            "reconstruction": (
                ("sample", "n_recon", "vertex", "feature"),
                recs[:, [n - 1 for n in keep]],
                {"units": "mm"},
            ),
        },
        coords={
            "sample": model["sample"].values,
            "n_modes": n_modes,
            "n_recon": keep,
            "feature": model["feature"].values,
        },
    )


def evaluation(model: xr.Dataset) -> xr.Dataset:
    k = model.sizes["mode"]
    n = np.arange(1, k + 1)
    ratio = model["explained_variance_ratio"].values
    return xr.Dataset(
        {
            "compactness": (("n_modes",), np.cumsum(ratio)),
            "generalization": (("n_modes",), 5.0 / n, {"units": "mm"}),
            "specificity": (("n_modes",), 2.0 + 0.3 * n, {"units": "mm"}),
        },
        coords={"n_modes": n},
    )


#: points per head vessel in :func:`whole_inputs`, and their length (mm)
VESSEL_K, VESSEL_LENGTH = 8, 30.0


def vessel_rows(p: dict, scale: float) -> np.ndarray:
    """The three head vessels of a tube sample (3 * VESSEL_K, 4: x, y, z, radius mm), scaled by
    ``scale``: straight lines from each ostium's centre along the wall's outward normal, of
    radius 0.7 rho (so a tube stays inside its ostium's contour, the GSDF zero contour)."""
    rows = []
    for k in range(len(BRANCHES)):
        xi, eta = np.array([p["xi_c"][k]]), np.array([p["eta_c"][k]])
        c, _, _ = centerline(p, eta)
        start = surface_points(p, xi, eta)[0]
        out = (start - c[0]) / np.linalg.norm(start - c[0])
        s = np.linspace(0.0, VESSEL_LENGTH, VESSEL_K)[:, None]
        r = np.full((VESSEL_K, 1), 0.7 * p["rho"][k])
        rows.append(np.hstack([start + s * out, r]) * scale)
    return np.vstack(rows)


def whole_inputs(n_samples: int = 6, n_xi: int = 48, n_eta: int = 60, seed: int = 0) -> dict:
    """A whole-aorta model of the tube cohort (stage 09's layout, with the head vessels as a
    second block: :func:`ssm_lib.pipeline.steps.pca.model_dataset`): ``pca`` the model,
    ``shapes`` (n_sample, n_vertex + 3 VESSEL_K, 4) the training shapes it was fitted on."""
    from ssm_lib.io.dataset import Dense
    from ssm_lib.pipeline.steps.pca import Shapes, model_dataset
    from ssm_lib.shape.model import ShapeModel

    params = tube_params(n_samples, seed)
    target = np.mean([centerline(p, np.zeros(1))[2] for p in params])
    xi, eta, faces = grid(n_xi, n_eta)
    parent = np.zeros((n_samples, n_xi * n_eta, 4))
    shapes = []
    for i, p in enumerate(params):
        s = target / centerline(p, np.zeros(1))[2]
        parent[i, :, :3] = surface_points(p, xi, eta) * s
        parent[i, :, 3] = gsdf_values(p, xi, eta)[0] * s
        shapes.append(np.vstack([parent[i], vessel_rows(p, s)]))
    shapes = np.asarray(shapes)
    centre = parent[:, :, :3].mean(axis=1, keepdims=True)
    shapes[:, :, :3] -= centre
    parent[:, :, :3] -= centre
    ids = [p["sample"] for p in params]
    dense = Dense(parent, ids, ["x", "y", "z", "gsdf"], {"xi": xi, "eta": eta}, faces, {})
    n_parent = n_xi * n_eta
    model = ShapeModel(vessel_points=3 * VESSEL_K).fit(shapes)
    cohort = Shapes(shapes, ids, n_parent, list(BRANCHES), VESSEL_K, {})
    ds = model_dataset(model, dense, {"n_xi": n_xi, "n_eta": n_eta}, {}, cohort)
    return {"pca": ds, "shapes": shapes}
