"""The interactive PC explorer server (stage 12, ``ssm explore``): a trame app with a slider per
mode, presets, a training-sample picker and an "export VTP" button; VTK renders on the server.

trame and vtk are imported inside the functions, so importing this module is cheap. The shape
convention is :func:`ssm_lib.viz.explorer.model_shape` (x, y, z, gsdf in mm).
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from ssm_lib.viz.explorer import gsdf_limit, model_arrays, model_shape

__all__ = ["NO_SAMPLE", "ExploreApp", "build_app", "current_shape", "serve"]

#: the picker's entry for "no sample: show the sliders' shape"
NO_SAMPLE = "(none: the sliders)"
_names = itertools.count()


def current_shape(arrays: dict, weights, sample: str | None = None, n_modes: int | None = None
                  ) -> tuple[np.ndarray, str]:
    """The shape to show (n_vertex, 4) mm and a one-line description (pure).

    ``weights``: sd per mode for the first modes (the sliders); with ``sample`` (a training
    sample id) the sample's reconstruction with its first ``n_modes`` scores instead.
    """
    if sample and sample != NO_SAMPLE:
        if sample not in arrays["samples"]:
            raise KeyError(f"sample {sample!r} is not in the model")
        k = len(arrays["variance"])
        n = k if n_modes is None else max(1, min(int(n_modes), k))
        sc = arrays["scores"][arrays["samples"].index(sample), :n]
        return model_shape(arrays, scores=sc), f"sample {sample}: reconstruction with {n} modes"
    w = np.asarray(weights, float)
    parts = [f"PC{arrays['modes'][i]} {v:+.2f} sd" for i, v in enumerate(w) if v]
    return model_shape(arrays, w), ", ".join(parts) if parts else "mean shape"


@dataclass
class ExploreApp:
    """A built (not yet started) explorer: ``server`` is the trame server, ``state`` its state.

    ``mesh`` is the pyvista PolyData shown (points in mm and its ``gsdf`` point field), updated
    in place on every change.
    """

    server: Any
    host: str
    port: int
    mesh: Any

    @property
    def state(self):
        return self.server.state

    def start(self, **kw):
        """Serve (blocking unless ``exec_mode``/``thread`` say otherwise) on host:port; port 0
        picks a free one. No browser is opened."""
        kw.setdefault("open_browser", False)
        return self.server.start(host=self.host, port=self.port, **kw)


def _pipeline(mesh, lim: float):
    """VTK render window showing ``mesh`` coloured by gsdf (red inside an ostium, blue outside)
    with its gsdf = 0 contour as black tubes."""
    import vtkmodules.vtkInteractionStyle
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (the rendering backend)
    from vtkmodules.vtkFiltersCore import (
        vtkContourFilter,
        vtkPolyDataNormals,
        vtkTubeFilter,
    )
    from vtkmodules.vtkRenderingCore import (
        vtkActor,
        vtkColorTransferFunction,
        vtkPolyDataMapper,
        vtkRenderer,
        vtkRenderWindow,
        vtkRenderWindowInteractor,
    )

    lut = vtkColorTransferFunction()
    lut.AddRGBPoint(-lim, 0.70, 0.09, 0.17)
    lut.AddRGBPoint(0.0, 0.97, 0.97, 0.97)
    lut.AddRGBPoint(lim, 0.13, 0.40, 0.67)
    normals = vtkPolyDataNormals()  # smooth (Gouraud) shading
    normals.SetInputData(mesh)
    normals.SplittingOff()
    mapper = vtkPolyDataMapper()
    mapper.SetInputConnection(normals.GetOutputPort())
    mapper.SetScalarModeToUsePointFieldData()
    mapper.SelectColorArray("gsdf")
    mapper.SetLookupTable(lut)
    mapper.SetScalarRange(-lim, lim)
    mapper.SetUseLookupTableScalarRange(True)
    surface = vtkActor()
    surface.SetMapper(mapper)

    contour = vtkContourFilter()
    contour.SetInputData(mesh)
    contour.SetInputArrayToProcess(0, 0, 0, 0, "gsdf")  # 0: point data
    contour.SetValue(0, 0.0)
    tube = vtkTubeFilter()
    tube.SetInputConnection(contour.GetOutputPort())
    tube.SetRadius(0.003 * mesh.length)
    tube.SetNumberOfSides(8)
    cmapper = vtkPolyDataMapper()
    cmapper.SetInputConnection(tube.GetOutputPort())
    cmapper.ScalarVisibilityOff()
    lines = vtkActor()
    lines.SetMapper(cmapper)
    lines.GetProperty().SetColor(0.0, 0.0, 0.0)

    renderer = vtkRenderer()
    renderer.SetBackground(1.0, 1.0, 1.0)
    renderer.AddActor(surface)
    renderer.AddActor(lines)
    window = vtkRenderWindow()
    window.AddRenderer(renderer)
    window.SetOffScreenRendering(1)
    window.SetSize(800, 700)
    interactor = vtkRenderWindowInteractor()
    interactor.SetRenderWindow(window)
    interactor.GetInteractorStyle().SetCurrentStyleToTrackballCamera()
    return window, renderer, contour


def build_app(model_ds: xr.Dataset, host: str = "127.0.0.1", port: int = 0, *,
              n_modes: int = 5, export_path: str | os.PathLike = "explorer_shape.vtp",
              name: str | None = None) -> ExploreApp:
    """Build the trame explorer for a stage-08 model (nothing is served until ``start``).

    Parameters
    ----------
    model_ds : xarray.Dataset
        The model (``mean``, ``components``, ``explained_variance``, ``scores``,
        ``feature_weight``, ``grid_faces``).
    host, port : where :meth:`ExploreApp.start` listens (default 127.0.0.1; port 0: any free).
    n_modes : int
        Modes with a slider (-3 to +3 sd) and presets (+-2 sd).
    export_path : path
        Default file of the "export VTP" button (state ``export_path``; relative paths are
        relative to the working folder when the button is pressed).
    name : str, optional
        The trame server's name (default: a new one per call, so apps do not share state).

    State (``app.state``): ``w0`` .. ``w{n-1}`` (sd), ``sample`` (an id or :data:`NO_SAMPLE`),
    ``n_recon`` (modes of the reconstruction), ``export_path``, ``status`` (what is shown, and
    ``updates``, the number of shape updates the server made).
    """
    import pyvista as pv
    from trame.app import get_server
    from trame.ui.vuetify3 import SinglePageWithDrawerLayout
    from trame.widgets import html
    from trame.widgets import vtk as vtk_widgets
    from trame.widgets import vuetify3 as v3

    from ssm_lib.viz.render import FRONT, cohort_camera

    a = model_arrays(model_ds)
    k = len(a["variance"])
    n_sl = max(0, min(int(n_modes), k))
    mean = a["mean"]
    mesh = pv.PolyData.from_regular_faces(np.ascontiguousarray(mean[:, :3]), a["faces"])
    mesh.point_data["gsdf"] = mean[:, 3].copy()
    window, renderer, _ = _pipeline(mesh, gsdf_limit(mean[:, 3]))
    pos, focal, up = cohort_camera([mean[:, :3]], FRONT, margin=1.15)
    cam = renderer.GetActiveCamera()
    cam.SetPosition(*pos)
    cam.SetFocalPoint(*focal)
    cam.SetViewUp(*up)
    cam.SetViewAngle(30.0)

    server = get_server(name or f"ssm-explore-{next(_names)}", client_type="vue3")
    state, ctrl = server.state, server.controller
    wkeys = [f"w{i}" for i in range(n_sl)]
    state.update({key: 0.0 for key in wkeys})
    state.update({"sample": NO_SAMPLE, "samples": [NO_SAMPLE] + a["samples"], "n_recon": k,
                  "export_path": str(export_path), "status": "mean shape", "updates": 0})

    def show(shape: np.ndarray, text: str) -> None:
        mesh.points = np.ascontiguousarray(shape[:, :3])
        mesh.point_data["gsdf"] = np.ascontiguousarray(shape[:, 3])
        mesh.Modified()
        state.updates += 1
        state.status = f"{text} | updates {state.updates}"
        ctrl.view_update()

    @state.change(*wkeys, "sample", "n_recon")
    def _on_change(**_):
        moved = any(key in state.modified_keys for key in wkeys)
        if moved and state.sample != NO_SAMPLE and "sample" not in state.modified_keys:
            state.sample = NO_SAMPLE  # touching a slider leaves the sample view
        weights = [float(state[key]) for key in wkeys]
        show(*current_shape(a, weights, state.sample, state.n_recon))

    def preset(mode: int, sd: float) -> None:
        with state:
            for i, key in enumerate(wkeys):
                state[key] = float(sd) if i == mode else 0.0
            state.sample = NO_SAMPLE

    def export_vtp() -> None:
        path = Path(state.export_path or "explorer_shape.vtp")
        path.parent.mkdir(parents=True, exist_ok=True)
        out = pv.PolyData.from_regular_faces(np.asarray(mesh.points).copy(), a["faces"])
        out.point_data["gsdf"] = np.asarray(mesh.point_data["gsdf"]).copy()
        out.save(str(path))
        state.status = f"wrote {path.resolve()} | updates {state.updates}"

    with SinglePageWithDrawerLayout(server) as layout:
        layout.title.set_text("Aorta SSM explorer")
        with layout.drawer, v3.VContainer(classes="pa-2"):
            html.Div("Modes (standard deviations)", classes="text-subtitle-2")
            for i, key in enumerate(wkeys):
                v3.VSlider(v_model=(key, 0.0), min=-3, max=3, step=0.1,
                           label=f"PC{a['modes'][i]} ({100 * a['ratio'][i]:.1f} %)",
                           thumb_label=True, hide_details=True, density="compact",
                           classes=f"ssm-slider-{i}")
            html.Div("Presets", classes="text-subtitle-2 mt-2")
            v3.VBtn("mean", click=(preset, "[-1, 0]"), size="small", classes="ma-1")
            for i in range(n_sl):
                for sd in (-2, 2):
                    v3.VBtn(f"PC{a['modes'][i]} {sd:+d} sd", click=(preset, f"[{i}, {sd}]"),
                            size="small", classes="ma-1")
            html.Div("Training sample", classes="text-subtitle-2 mt-2")
            v3.VSelect(v_model=("sample", NO_SAMPLE), items=("samples",), density="compact",
                       hide_details=True, classes="ssm-sample")
            v3.VSlider(v_model=("n_recon", k), min=1, max=k, step=1, label="modes",
                       thumb_label=True, hide_details=True, density="compact",
                       classes="ssm-n")
            html.Div("Export", classes="text-subtitle-2 mt-2")
            v3.VTextField(v_model=("export_path", str(export_path)), density="compact",
                          hide_details=True, label="VTP file")
            v3.VBtn("export VTP", click=export_vtp, size="small", classes="ma-1 ssm-export")
            html.Div("{{ status }}", id="ssm-status", classes="text-caption mt-2")
        with layout.content, v3.VContainer(fluid=True, classes="pa-0 fill-height"):
            view = vtk_widgets.VtkRemoteView(window, interactive_ratio=1)
            ctrl.view_update = view.update

    return ExploreApp(server=server, host=host, port=int(port), mesh=mesh)


def serve(model_ds: xr.Dataset, host: str = "127.0.0.1", port: int = 0, **kw) -> None:
    """Build the explorer (:func:`build_app`, ``**kw`` passed on) and serve it until stopped."""
    build_app(model_ds, host, port, **kw).start()
