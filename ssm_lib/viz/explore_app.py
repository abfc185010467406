"""The interactive PC explorer server (stage 14, ``ssm explore``): a trame app with a slider per
mode, presets, a training-sample picker and an "export VTP" button; VTK renders on the server.
A whole-aorta model is shown as its whole surface (the parent with its head vessels as tubes,
:func:`whole_shape`), a parent-only one as the parent coloured by GSDF.

trame and vtk are imported inside the functions, so importing this module is cheap. The shape
convention is :func:`ssm_lib.viz.explorer.model_shape` (x, y, z, gsdf in mm).

Exports go only into one folder (:func:`safe_export_path`, :func:`write_export`): the name typed
in the page is a bare file name, never a path, and an existing file is never overwritten.
The websocket that drives the app takes only this page's own origin (:func:`origin_allowed`, an
aiohttp middleware) and a secret made for each launch (in :attr:`ExploreApp.url`), so another
web site open in the same browser cannot drive it.
"""

from __future__ import annotations

import ipaddress
import itertools
import logging
import os
import secrets
import shutil
import socket
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import xarray as xr

from ssm_lib.geometry.mesh import save_mesh
from ssm_lib.viz.explorer import (
    gsdf_limit,
    model_arrays,
    model_shape,
    vessel_arrays,
    whole_colours,
)

__all__ = [
    "DEFAULT_EXPORT_DIR",
    "DEFAULT_EXPORT_NAME",
    "EXPORT_SUFFIXES",
    "NO_SAMPLE",
    "ExploreApp",
    "build_app",
    "current_scores",
    "current_shape",
    "host_warning",
    "origin_allowed",
    "safe_export_path",
    "serve",
    "vessel_rows",
    "whole_shape",
    "write_export",
]

log = logging.getLogger(__name__)

#: the picker's entry for "no sample: show the sliders' shape"
NO_SAMPLE = "(none: the sliders)"
#: where "export VTP" writes unless told otherwise (relative to the working folder)
DEFAULT_EXPORT_DIR = Path("reports") / "exports"
DEFAULT_EXPORT_NAME = "explorer_shape.vtp"
#: the mesh formats an export may have (pyvista picks the writer from the suffix)
EXPORT_SUFFIXES = (".vtp", ".stl", ".ply")
_MAX_NUMBERED = 10_000
#: bind addresses that listen on every interface: the page's host name is not known in advance
_WILDCARD_HOSTS = {"", "0.0.0.0", "::", "*"}
_DEFAULT_PORTS = {"http": 80, "https": 443}
_names = itertools.count()


def _is_loopback(host: str) -> bool:
    host = host.strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_warning(host: str) -> str | None:
    """The one-line warning for a listening address other than this machine's loopback
    (127.0.0.1, localhost, ::1), or None."""
    if _is_loopback(host):
        return None
    return (
        f"ssm explore: warning: --host {host} listens beyond this machine and the explorer "
        "has no authentication (only the secret in its link, sent unencrypted): anyone who "
        "can reach the port can drive it and write into the export folder"
    )


def _host_port(netloc: str, scheme: str) -> tuple[str, int | None] | None:
    """(lower-case host, port with the scheme's default) of ``host[:port]``, None if malformed."""
    if not netloc or "@" in netloc:
        return None
    try:
        split = urlsplit(f"//{netloc}")
        host, port = split.hostname, split.port
    except ValueError:
        return None
    return (host, port or _DEFAULT_PORTS.get(scheme)) if host else None


def origin_allowed(
    origin: str | None, host_header: str | None, scheme: str, served_host: str, served_port: int
) -> bool:
    """Whether a websocket handshake comes from the explorer's own page (pure).

    The browser's ``Origin`` must be exactly ``scheme://`` + the ``Host`` it addressed (same
    scheme, host and port), and that host must be the one the server listens on: a server on
    127.0.0.1 takes ``http://127.0.0.1:PORT`` only (not ``localhost``, which a DNS-rebinding
    page could pose as), one on ``localhost`` only ``http://localhost:PORT``. A server on every
    interface (0.0.0.0, ::) cannot know the names it is reached by, so there the port must
    match and Origin must match Host. A missing or ``null`` Origin is refused: browsers always
    send it, and other clients still need the launch secret.
    """
    if not origin or not host_header:
        return False
    try:
        split = urlsplit(origin)
    except ValueError:
        return False
    if split.scheme != scheme or split.path or split.query or split.fragment:
        return False
    page = _host_port(host_header, scheme)
    if page is None or _host_port(split.netloc, scheme) != page:
        return False
    bound = served_host.strip("[]").lower()
    if bound in _WILDCARD_HOSTS:
        return page[1] == served_port
    return page == (bound, served_port)


def _origin_guard(wslink_server):
    """An aiohttp middleware for wslink's web server: refuse (HTTP 403) a websocket handshake
    whose Origin is not the page's (:func:`origin_allowed`) before wslink sees it."""
    from aiohttp import web

    ws_paths = {"/" + route.lstrip("/") for route in wslink_server.config.get("ws", {})}

    @web.middleware
    async def guard(request, handler):
        # any upgrade request, and anything on the websocket route, upgrade header or not
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        if upgrade or request.path in ws_paths:
            origin = request.headers.get("Origin")
            if not origin_allowed(
                origin,
                request.headers.get("Host"),
                request.scheme,
                wslink_server.host,
                wslink_server.get_port(),
            ):
                log.warning(
                    "ssm explore: refused a websocket from origin %r (host %r)",
                    origin,
                    request.headers.get("Host"),
                )
                raise web.HTTPForbidden(text="ssm explore: this page's origin is not allowed")
        return await handler(request)

    return guard


def safe_export_path(export_dir: str | os.PathLike, name: str) -> Path:
    """``export_dir / name`` for a name typed in the page, or ValueError with a one-line reason
    (pure: nothing on disk is looked at).

    The name must be a bare file name: no folder separator of any system (so no ``..`` and no
    absolute path), not hidden (no leading dot), no control character or ``:`` (a Windows drive
    or stream), a suffix from :data:`EXPORT_SUFFIXES` and at most 255 bytes. Surrounding
    blanks are dropped.
    """
    text = str(name or "").strip()
    shown = text if len(text) <= 60 else text[:57] + "..."
    suffixes = ", ".join(EXPORT_SUFFIXES)
    if not text:
        raise ValueError(f"no file name given (e.g. shape.vtp; it goes into {export_dir})")
    # both separators whatever the OS: a Windows path typed on Linux is still a path
    if "/" in text or "\\" in text or (os.altsep and os.altsep in text):
        raise ValueError(
            f"{shown!r} is a path: give a bare file name such as shape.vtp "
            f"(exports go into {export_dir})"
        )
    if text in (".", ".."):
        raise ValueError(f"{shown!r} is a folder, not a file name")
    if text.startswith("."):
        raise ValueError(f"{shown!r} is a hidden name: start it with a letter or digit")
    if ":" in text or any(ord(c) < 32 or ord(c) == 127 for c in text):
        raise ValueError(f"{shown!r} has a ':' or a control character")
    if Path(text).suffix.lower() not in EXPORT_SUFFIXES or Path(text).stem == "":
        raise ValueError(f"{shown!r} must end in {suffixes}")
    if len(text.encode("utf-8", "surrogatepass")) > 255:
        raise ValueError("the file name is longer than 255 bytes")
    return Path(export_dir) / text


def _numbered(name: str):
    """``name``, then ``stem-1.ext``, ``stem-2.ext`` ... (the candidates for a new file)."""
    stem, suffix = os.path.splitext(name)
    yield name
    for i in range(1, _MAX_NUMBERED):
        yield f"{stem}-{i}{suffix}"


def write_export(export_dir: str | os.PathLike, name: str, data: bytes) -> Path:
    """Write ``data`` as a new file ``name`` (checked by :func:`safe_export_path`) in
    ``export_dir`` (created if missing) and return its path.

    An existing entry of that name (file, folder or symlink, even a dangling one) is left alone
    and the next free numbered name is used: ``shape.vtp`` -> ``shape-1.vtp`` -> ``shape-2.vtp``.
    Each candidate is created with O_CREAT | O_EXCL | O_NOFOLLOW relative to a descriptor of the
    resolved folder, so two exports never race for one name and a symlink planted in the folder
    cannot send the bytes elsewhere.
    """
    first = safe_export_path(export_dir, name).name
    folder = Path(export_dir)
    folder.mkdir(parents=True, exist_ok=True)
    folder = folder.resolve()
    flags = (
        os.O_WRONLY
        | os.O_CREAT
        | os.O_EXCL
        | getattr(os, "O_NOFOLLOW", 0)
        | getattr(os, "O_BINARY", 0)
    )
    dir_fd = None
    if os.open in os.supports_dir_fd:  # POSIX; Windows has no dir_fd (and no symlink race)
        dir_fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        for candidate in _numbered(first):
            target = folder / candidate
            if target.parent != folder:  # cannot happen for a checked name; never write outside
                raise ValueError(f"{candidate!r} is not inside {folder}")
            try:
                fd = os.open(
                    candidate if dir_fd is not None else target, flags, 0o644, dir_fd=dir_fd
                )
            except FileExistsError:
                continue
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
            except BaseException:
                os.unlink(candidate if dir_fd is not None else target, dir_fd=dir_fd)
                raise
            return target
        raise ValueError(f"{folder} already has {first} and {_MAX_NUMBERED - 1} numbered copies")
    finally:
        if dir_fd is not None:
            os.close(dir_fd)


def _mesh_bytes(mesh, suffix: str) -> bytes:
    """The mesh as a file of this suffix, in memory: VTK's writers only take a file name, so
    write it in a private temporary folder (0700, ours alone) and read it back."""
    tmp = tempfile.mkdtemp(prefix="ssm-export-")
    try:
        path = Path(tmp) / f"shape{suffix.lower()}"
        save_mesh(mesh, path)
        return path.read_bytes()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def current_scores(
    arrays: dict, weights, sample: str | None = None, n_modes: int | None = None
) -> tuple[np.ndarray, str]:
    """The scores of the shape to show and a one-line description (pure).

    ``weights``: sd per mode for the first modes (the sliders); with ``sample`` (a training
    sample id) the sample's first ``n_modes`` scores instead (its reconstruction).
    """
    if sample and sample != NO_SAMPLE:
        if sample not in arrays["samples"]:
            raise KeyError(f"sample {sample!r} is not in the model")
        k = len(arrays["variance"])
        n = k if n_modes is None else max(1, min(int(n_modes), k))
        sc = arrays["scores"][arrays["samples"].index(sample), :n]
        return sc, f"sample {sample}: reconstruction with {n} modes"
    w = np.asarray(weights, float)
    parts = [f"PC{arrays['modes'][i]} {v:+.2f} sd" for i, v in enumerate(w) if v]
    sc = w * np.sqrt(np.maximum(arrays["variance"][: len(w)], 0.0))
    return sc, ", ".join(parts) if parts else "mean shape"


def current_shape(
    arrays: dict, weights, sample: str | None = None, n_modes: int | None = None
) -> tuple[np.ndarray, str]:
    """The parent shape to show (n_vertex, 4) mm and a one-line description (pure; the
    arguments as :func:`current_scores`)."""
    sc, text = current_scores(arrays, weights, sample, n_modes)
    return model_shape(arrays, scores=sc), text


def vessel_rows(vessels: dict, scores) -> np.ndarray:
    """The head-vessel rows (n_slot * k, 4: x, y, z, radius mm) of the model point with these
    scores, for the :func:`ssm_lib.viz.explorer.vessel_arrays` of a whole-aorta model (pure)."""
    sc = np.asarray(scores, float)
    wt = vessels["weight"]
    return (vessels["mean"] * wt + np.tensordot(sc, vessels["components"][: len(sc)], axes=1)) / wt


def whole_shape(arrays: dict, vessels: dict, scores, n_xi: int):
    """The whole-aorta surface (:func:`ssm_lib.shape.generate.whole_mesh`: the parent with its
    head vessels as tubes joined at the ostia; cell field ``label``) of the model point with
    these scores."""
    from ssm_lib.shape.generate import whole_mesh

    parent = model_shape(arrays, scores=scores)
    values = np.vstack([parent, vessel_rows(vessels, scores)])
    return whole_mesh(values, arrays["faces"], n_xi, len(parent), vessels["slots"], vessels["k"])


@dataclass
class ExploreApp:
    """A built (not yet started) explorer: ``server`` is the trame server, ``state`` its state.

    ``mesh`` is the pyvista PolyData of the parent (points in mm and its ``gsdf`` point field),
    ``whole`` (a whole-aorta model only, else None) the whole surface with its head vessels
    (cell field ``label``); both are updated in place on every change.
    """

    server: Any
    host: str
    port: int
    mesh: Any
    #: this launch's websocket secret (the page learns it from :attr:`url`)
    secret: str = field(default="", repr=False)
    whole: Any = None

    @property
    def state(self):
        return self.server.state

    @property
    def url(self) -> str:
        """The page's address with the launch secret: trame's client reads ``?secret=`` from
        its URL (and then drops it from the address bar). The bound port once serving."""
        host = self.host
        if self.server.running:
            host = self.server.server_options.host
        if host.strip("[]") in _WILDCARD_HOSTS:
            host = socket.gethostname()  # what other machines would type
        elif ":" in host and not host.startswith("["):
            host = f"[{host}]"
        port = self.server.port if self.server.running else self.port
        return f"http://{host}:{port}/?secret={self.secret}"

    def start(self, on_ready: Callable[[str], None] | None = None, **kw):
        """Serve (blocking unless ``exec_mode``/``thread`` say otherwise) on host:port; port 0
        picks a free one. No browser is opened; ``on_ready(url)`` is called once it listens,
        with :attr:`url`."""
        kw.setdefault("open_browser", False)
        # trame's banner shows the address without the secret, which cannot connect
        kw.setdefault("show_connection_info", False)
        if on_ready is not None:
            self.server.controller.on_server_ready.add(lambda **_: on_ready(self.url))
        # the origin check is an aiohttp middleware: no other wslink backend
        kw["backend"] = "aiohttp"
        return self.server.start(host=self.host, port=self.port, **kw)


def _pipeline(mesh, lim: float, whole=None, colours=()):
    """VTK render window showing ``mesh`` coloured by gsdf (red inside an ostium, blue outside)
    with its gsdf = 0 contour as black tubes; with ``whole`` (a PolyData with cell field
    ``label``) a third actor draws it, label i in ``colours[i]`` (matplotlib names).
    Returns the window, the renderer and the actors (surface, contour lines, whole or None)."""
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

    def coloured(data, field: str, on_cells: bool, table, lo: float, hi: float):
        """An actor drawing ``data`` smooth-shaded (Gouraud), coloured by ``field``."""
        normals = vtkPolyDataNormals()
        normals.SetInputData(data)
        normals.SplittingOff()
        mapper = vtkPolyDataMapper()
        mapper.SetInputConnection(normals.GetOutputPort())
        if on_cells:
            mapper.SetScalarModeToUseCellFieldData()
        else:
            mapper.SetScalarModeToUsePointFieldData()
        mapper.SelectColorArray(field)
        mapper.SetLookupTable(table)
        mapper.SetScalarRange(lo, hi)
        mapper.SetUseLookupTableScalarRange(True)
        actor = vtkActor()
        actor.SetMapper(mapper)
        return actor

    surface = coloured(mesh, "gsdf", False, lut, -lim, lim)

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
    whole_actor = None
    if whole is not None:
        from matplotlib.colors import to_rgb
        from vtkmodules.vtkCommonCore import vtkLookupTable

        table = vtkLookupTable()
        table.SetNumberOfTableValues(len(colours))
        for i, name in enumerate(colours):
            table.SetTableValue(i, *to_rgb(name), 1.0)
        table.SetTableRange(0, len(colours) - 1)
        table.Build()
        whole_actor = coloured(whole, "label", True, table, 0, len(colours) - 1)
        renderer.AddActor(whole_actor)
    window = vtkRenderWindow()
    window.AddRenderer(renderer)
    window.SetOffScreenRendering(1)
    window.SetSize(800, 700)
    interactor = vtkRenderWindowInteractor()
    interactor.SetRenderWindow(window)
    interactor.GetInteractorStyle().SetCurrentStyleToTrackballCamera()
    return window, renderer, (surface, lines, whole_actor)


def build_app(
    model_ds: xr.Dataset,
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    n_modes: int = 5,
    export_dir: str | os.PathLike = DEFAULT_EXPORT_DIR,
    export_name: str = DEFAULT_EXPORT_NAME,
    name: str | None = None,
) -> ExploreApp:
    """Build the trame explorer for a stage-08 model (nothing is served until ``start``).

    Parameters
    ----------
    model_ds : xarray.Dataset
        The model (``mean``, ``components``, ``explained_variance``, ``scores``,
        ``feature_weight``, ``grid_faces``).
    host, port : where :meth:`ExploreApp.start` listens (default 127.0.0.1; port 0: any free).
    n_modes : int
        Modes with a slider (-3 to +3 sd) and presets (+-2 sd).
    export_dir : path
        The only folder "export VTP" writes into (created on the first export; a relative one
        is taken from the working folder now).
    export_name : str
        The default file name in the page (state ``export_name``): a bare name ending in
        .vtp, .stl or .ply (:func:`safe_export_path`); a refused one is said in ``status``.
    name : str, optional
        The trame server's name (default: a new one per call, so apps do not share state).

    State (``app.state``): ``w0`` .. ``w{n-1}`` (sd), ``sample`` (an id or :data:`NO_SAMPLE`),
    ``n_recon`` (modes of the reconstruction), ``whole`` (a whole-aorta model: show the whole
    surface, the parent with its head vessels, default on), ``shown`` ("whole" or "parent":
    what is drawn and exported), ``export_name``, ``status`` (what is shown, and ``updates``,
    the number of shape updates the server made).

    With a whole-aorta model the view shows the whole surface (parent grey, BCA red, LCCA
    green, LSA blue), rebuilt for every change (1-5 s); "export VTP" then writes it with
    its cell field ``label``. A model point whose surface cannot be built shows the parent and
    says why in ``status``.
    """
    import pyvista as pv
    from trame.app import get_server
    from trame.ui.vuetify3 import SinglePageWithDrawerLayout
    from trame.widgets import html
    from trame.widgets import vtk as vtk_widgets
    from trame.widgets import vuetify3 as v3

    from ssm_lib.io.dataset import parent_rows
    from ssm_lib.shape.metrics import metrics_text, shape_metrics
    from ssm_lib.viz.explorer import mode_note
    from ssm_lib.viz.render import arch_view, cohort_camera

    safe_export_path(export_dir, export_name)  # a bad default fails here, not on the button
    export_dir = Path(export_dir).resolve()
    a = model_arrays(model_ds)
    va = vessel_arrays(model_ds)
    n_xi = int(model_ds.attrs.get("n_xi", 0))
    k = len(a["variance"])
    n_sl = max(0, min(int(n_modes), k))
    mean = a["mean"]
    mesh = pv.PolyData.from_regular_faces(np.ascontiguousarray(mean[:, :3]), a["faces"])
    mesh.point_data["gsdf"] = mean[:, 3].copy()
    whole = None
    if va is not None:
        whole = pv.PolyData()
        whole.copy_from(whole_shape(a, va, np.zeros(0), n_xi), deep=True)
    window, renderer, (surface_actor, lines_actor, whole_actor) = _pipeline(
        mesh, gsdf_limit(mean[:, 3]), whole, whole_colours(va["slots"]) if va else ()
    )
    pos, focal, up = cohort_camera([mean[:, :3]], arch_view(mean[:, :3]), margin=1.15)
    cam = renderer.GetActiveCamera()
    cam.SetPosition(*pos)
    cam.SetFocalPoint(*focal)
    cam.SetViewUp(*up)
    cam.SetViewAngle(30.0)

    server = get_server(name or f"ssm-explore-{next(_names)}", client_type="vue3")
    state, ctrl = server.state, server.controller
    secret = secrets.token_urlsafe(32)

    def on_bind(wslink_server) -> None:
        # trame's start() hands the protocol --authKey from the command line (default
        # "wslink-secret", the same for every trame app) before calling this hook; replace it
        # with this launch's secret, before the server listens
        server.protocol.updateSecret(secret)
        # the app is not frozen until the server starts, so a middleware can still be added
        wslink_server.app.middlewares.append(_origin_guard(wslink_server))

    ctrl.on_server_bind.add(on_bind)
    wkeys = [f"w{i}" for i in range(n_sl)]
    state.update({key: 0.0 for key in wkeys})
    state.update(
        {
            "sample": NO_SAMPLE,
            "samples": [NO_SAMPLE] + a["samples"],
            "n_recon": k,
            "export_name": str(export_name),
            "export_dir": str(export_dir),
            "has_vessels": va is not None,
            "whole": va is not None,
            "shown": "whole" if va is not None else "parent",
            "status": "mean shape" + (" | whole aorta" if va is not None else ""),
            "metrics": "",
            "updates": 0,
        }
    )

    xi_eta = None
    if "xi" in parent_rows(model_ds).coords:
        p = parent_rows(model_ds)
        xi_eta = (p["xi"].values, p["eta"].values)
    mean_metrics = shape_metrics(mean, *xi_eta, a["faces"]) if xi_eta else None

    def show(scores: np.ndarray, text: str) -> None:
        shape = model_shape(a, scores=scores)
        mesh.points = np.ascontiguousarray(shape[:, :3])
        mesh.point_data["gsdf"] = np.ascontiguousarray(shape[:, 3])
        mesh.Modified()
        shown = "parent"
        if whole is not None and state.whole:
            try:
                whole.copy_from(whole_shape(a, va, scores, n_xi), deep=True)
                whole.Modified()
                shown = "whole"
                text += " | whole aorta"
            except Exception as exc:  # a model point the surface cannot be built for
                text += f" | whole surface failed ({exc}): the parent is shown"
        if whole_actor is not None:
            whole_actor.SetVisibility(shown == "whole")
        surface_actor.SetVisibility(shown == "parent")
        lines_actor.SetVisibility(shown == "parent")
        if mean_metrics is not None:  # the shape on screen in clinical terms
            try:
                state.metrics = metrics_text(
                    shape_metrics(shape, *xi_eta, a["faces"]), mean_metrics
                )
            except Exception as exc:  # a model point with a contour the metrics cannot read
                state.metrics = f"no metrics ({exc})"
        state.shown = shown
        state.updates += 1
        state.status = f"{text} | updates {state.updates}"
        ctrl.view_update()

    @state.change(*wkeys, "sample", "n_recon", "whole")
    def _on_change(**_):
        moved = any(key in state.modified_keys for key in wkeys)
        if moved and state.sample != NO_SAMPLE and "sample" not in state.modified_keys:
            state.sample = NO_SAMPLE  # touching a slider leaves the sample view
        weights = [float(state[key]) for key in wkeys]
        show(*current_scores(a, weights, state.sample, state.n_recon))

    def preset(mode: int, sd: float) -> None:
        with state:
            for i, key in enumerate(wkeys):
                state[key] = float(sd) if i == mode else 0.0
            state.sample = NO_SAMPLE

    def export_vtp() -> None:
        # the name comes from the browser: check it before anything touches the disk
        try:
            suffix = safe_export_path(export_dir, state.export_name).suffix
        except ValueError as exc:
            state.status = f"export refused: {exc} | updates {state.updates}"
            return
        if state.shown == "whole":  # the whole surface with its cell labels
            out = whole.copy(deep=True)
        else:
            out = pv.PolyData.from_regular_faces(np.asarray(mesh.points).copy(), a["faces"])
            out.point_data["gsdf"] = np.asarray(mesh.point_data["gsdf"]).copy()
        try:
            path = write_export(export_dir, state.export_name, _mesh_bytes(out, suffix))
        except (OSError, ValueError) as exc:
            state.status = f"export failed: {exc} | updates {state.updates}"
            return
        state.status = f"wrote {path} | updates {state.updates}"

    with SinglePageWithDrawerLayout(server) as layout:
        layout.title.set_text("Aorta SSM explorer")
        with layout.drawer, v3.VContainer(classes="pa-2"):
            html.Div("Modes (standard deviations)", classes="text-subtitle-2")
            for i, key in enumerate(wkeys):
                v3.VSlider(
                    v_model=(key, 0.0),
                    min=-3,
                    max=3,
                    step=0.1,
                    label=f"PC{a['modes'][i]} ({mode_note(a, i)})",
                    thumb_label=True,
                    hide_details=True,
                    density="compact",
                    classes=f"ssm-slider-{i}",
                )
            html.Div("Presets", classes="text-subtitle-2 mt-2")
            v3.VBtn("mean", click=(preset, "[-1, 0]"), size="small", classes="ma-1")
            for i in range(n_sl):
                for sd in (-2, 2):
                    v3.VBtn(
                        f"PC{a['modes'][i]} {sd:+d} sd",
                        click=(preset, f"[{i}, {sd}]"),
                        size="small",
                        classes="ma-1",
                    )
            if va is not None:
                v3.VSwitch(
                    v_model=("whole", True),
                    label="whole aorta (head vessels as tubes)",
                    color="primary",
                    density="compact",
                    hide_details=True,
                    classes="ssm-whole",
                )
            html.Div("Training sample", classes="text-subtitle-2 mt-2")
            v3.VSelect(
                v_model=("sample", NO_SAMPLE),
                items=("samples",),
                density="compact",
                hide_details=True,
                classes="ssm-sample",
            )
            v3.VSlider(
                v_model=("n_recon", k),
                min=1,
                max=k,
                step=1,
                label="modes",
                thumb_label=True,
                hide_details=True,
                density="compact",
                classes="ssm-n",
            )
            html.Div("Export", classes="text-subtitle-2 mt-2")
            v3.VTextField(
                v_model=("export_name", str(export_name)),
                density="compact",
                hide_details=True,
                label="file name (.vtp, .stl, .ply)",
                classes="ssm-export-name",
            )
            html.Div("into {{ export_dir }}", classes="text-caption")
            v3.VBtn("export VTP", click=export_vtp, size="small", classes="ma-1 ssm-export")
            html.Div("{{ status }}", id="ssm-status", classes="text-caption mt-2")
            html.Div("{{ metrics }}", id="ssm-metrics", classes="text-caption mt-1")
        with layout.content, v3.VContainer(fluid=True, classes="pa-0 fill-height"):
            view = vtk_widgets.VtkRemoteView(window, interactive_ratio=1)
            ctrl.view_update = view.update

    return ExploreApp(
        server=server, host=host, port=int(port), mesh=mesh, secret=secret, whole=whole
    )


def serve(
    model_ds: xr.Dataset,
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    on_ready: Callable[[str], None] | None = None,
    **kw,
) -> None:
    """Build the explorer (:func:`build_app`, ``**kw`` passed on) and serve it until stopped;
    ``on_ready(url)`` gets the page's address with its secret once it listens."""
    build_app(model_ds, host, port, **kw).start(on_ready=on_ready)
