"""A closed triangle surface from a binary mask (a segmentation's label), in world millimetres.

The steps, each the usual one for a vessel lumen:

0. keep the mask's largest face-connected piece (3D Slicer's "keep largest island");
1. crop the mask to its bounding box (plus a margin) and resample it to isotropic voxels, linearly
   (CT slices are often 2-3 times thicker than the in-plane pixels; marching cubes on the raw grid
   would give staircases along the slices);
2. anti-alias it: a Gaussian of ``sigma`` mm on the 0/1 mask, so that the 0.5 level set runs
   between the voxel centres instead of along their faces;
3. VTK's flying edges (marching cubes) at 0.5, the largest connected piece;
4. windowed-sinc smoothing (Taubin's, which does not shrink the surface as Laplacian smoothing
   does; :meth:`pyvista.PolyData.smooth_taubin`);
5. decimation to ``target_faces`` triangles by quadric edge collapse (the ``fast-simplification``
   package: 2.4 s where VTK's quadric decimation took 16.5 s and its decimate-pro 17 s, leaving
   holes, on 320 k triangles), or VTK's quadric decimation when that leaves the surface open or
   not manifold; the surface as it is when neither keeps it closed and manifold;
6. triangles facing outward.

Why VTK's flying edges and not scikit-image's marching cubes: the same surface, no further
dependency, and several times faster on a 512 x 512 x 300 volume.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mask_surface"]


def _closed_manifold(mesh) -> bool:
    from ssm_lib.geometry.mesh import edge_face_counts, faces_array

    if mesh.n_cells == 0:
        return False
    _, counts = edge_face_counts(faces_array(mesh))
    return bool((counts == 2).all())


def mask_surface(
    mask: np.ndarray,
    index_to_world: np.ndarray,
    *,
    iso: float | None = None,
    sigma: float | None = None,
    smoothing: int = 20,
    pass_band: float = 0.1,
    target_faces: int = 80_000,
):
    """The surface of a binary mask.

    Parameters
    ----------
    mask : bool array (ni, nj, nk)
        The voxels inside, indexed (i, j, k).
    index_to_world : array (4, 4)
        Voxel index (i, j, k, 1) to world position (mm), e.g. RAS.
    iso : float, optional
        The isotropic voxel size (mm) the mask is resampled to; default the smallest spacing, at
        least 0.5 mm.
    sigma : float, optional
        The anti-aliasing Gaussian's standard deviation (mm); default one isotropic voxel.
    smoothing, pass_band
        Windowed-sinc smoothing iterations and pass band (0: none).
    target_faces : int
        Decimate to about this many triangles (0: keep all).

    Returns
    -------
    pyvista.PolyData
        A closed triangle surface in world mm, facing outward.

    Raises
    ------
    ValueError
        The mask is empty.
    """
    import pyvista as pv
    from scipy import ndimage as ndi

    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("the mask is empty")
    a = np.asarray(index_to_world, dtype=np.float64)
    spacing = np.linalg.norm(a[:3, :3], axis=0)
    iso = float(iso) if iso else max(float(spacing.min()), 0.5)
    sigma = float(sigma) if sigma is not None else iso

    # 1. crop to the bounding box, padded with zeros beyond the Gaussian's reach (the surface
    # closes where the mask meets the volume's border), and resample
    lo, hi = _bounding_box(mask)
    box = tuple(slice(a0, a1) for a0, a1 in zip(lo, hi, strict=True))
    island = _largest_island(mask[box])
    sub_lo, sub_hi = _bounding_box(island)  # the island's own box, inside the mask's
    island = island[tuple(slice(a0, a1) for a0, a1 in zip(sub_lo, sub_hi, strict=True))]
    lo = lo + sub_lo
    pad = 2 + np.ceil(3 * sigma / spacing).astype(int)
    crop = np.pad(island.astype(np.float32), [(int(w), int(w)) for w in pad])
    origin_index = lo - pad  # the mask index of the crop's first voxel
    shape_out = np.maximum(np.round(np.array(crop.shape) * spacing / iso).astype(int), 2)
    zoomed = crop
    for axis, n in enumerate(shape_out):
        zoomed = _resample_axis(zoomed, axis, int(n))
    # 2. anti-alias
    if sigma > 0:
        zoomed = ndi.gaussian_filter(zoomed, sigma / iso)
    # 3. the 0.5 level set, in resampled index space
    grid = pv.ImageData(dimensions=zoomed.shape, spacing=(1.0, 1.0, 1.0))
    grid.point_data["m"] = np.asfortranarray(zoomed).ravel(order="K")
    surf = grid.contour([0.5], scalars="m", method="flying_edges")
    surf = surf.connectivity("largest").extract_surface(algorithm="dataset_surface")
    surf.clear_data()  # the filters' cell ids, no longer the cells' after cleaning
    surf = surf.triangulate().clean()
    # resampled index -> mask index (zoom maps the first and last samples onto each other)
    scale = (np.array(crop.shape) - 1) / (np.array(zoomed.shape) - 1)
    ijk = np.asarray(surf.points) * scale + origin_index
    surf.points = ijk @ a[:3, :3].T + a[:3, 3]
    # 4. smoothing
    if smoothing > 0:
        surf = surf.smooth_taubin(n_iter=int(smoothing), pass_band=pass_band)
    surf = pv.PolyData.from_regular_faces(np.asarray(surf.points), surf.triangulate().regular_faces)
    # 5. decimation, keeping the surface closed and manifold
    if target_faces and surf.n_cells > target_faces:
        reduction = 1.0 - target_faces / surf.n_cells
        full = surf
        for method in ("fast", "vtk"):
            if method == "fast":  # quadric edge collapse, 7 times faster than VTK's here
                import fast_simplification

                p, f = fast_simplification.simplify(
                    np.asarray(full.points), full.regular_faces, reduction
                )
                dec = pv.PolyData.from_regular_faces(p, f)
            else:
                dec = full.decimate(reduction, volume_preservation=True)
            dec = dec.triangulate().clean()
            if _closed_manifold(dec):
                surf = dec
                break
    surf = pv.PolyData.from_regular_faces(np.asarray(surf.points), surf.regular_faces)
    # 6. outward
    if _signed_volume(surf) < 0:
        surf = pv.PolyData.from_regular_faces(np.asarray(surf.points), surf.regular_faces[:, ::-1])
    return surf


def _largest_island(mask: np.ndarray) -> np.ndarray:
    """The largest face-connected piece of a mask. Marching cubes on the mask itself keeps
    voxels that touch only along an edge or at a corner apart; the anti-aliasing blur would
    join them (saitta 0003: a 3,057-voxel piece of a head vessel, 16 mm long, hangs on by its
    edges), so they are dropped first, with the specks apart from the aorta."""
    from scipy import ndimage as ndi

    labels, n = ndi.label(mask)  # 6-connectivity
    if n <= 1:
        return mask
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def _bounding_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and one-past-last index of the True voxels along each axis."""
    lo, hi = [], []
    for axis in range(3):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != axis)))
        lo.append(hit[0])
        hi.append(hit[-1] + 1)
    return np.array(lo), np.array(hi)


def _resample_axis(a: np.ndarray, axis: int, n: int) -> np.ndarray:
    """Linear resampling of ``a`` to ``n`` samples along ``axis``, the first and last samples
    kept in place (as ``scipy.ndimage.zoom(order=1, grid_mode=False)``, 20 times faster)."""
    m = a.shape[axis]
    if n == m:
        return a
    x = np.arange(n) * ((m - 1) / (n - 1))
    i0 = np.minimum(np.floor(x).astype(np.int64), m - 2)
    w = (x - i0).astype(a.dtype)
    shape = [1] * a.ndim
    shape[axis] = n
    w = w.reshape(shape)
    return np.take(a, i0, axis=axis) * (1 - w) + np.take(a, i0 + 1, axis=axis) * w


def _signed_volume(surf) -> float:
    p = np.asarray(surf.points)[surf.regular_faces]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)
