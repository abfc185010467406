"""Stage 13 explorers: the standalone HTML page (plotly, file://) and the trame app, driven in
headless Chromium (Debian's /usr/bin/chromium through playwright), plus their pure parts.

The browser tests skip when chromium or playwright is missing, unless SSM_REQUIRE_BROWSER=1
(CI), which makes that a failure.
"""

from __future__ import annotations

import concurrent.futures
import io
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from figure_fixtures import cohort_inputs

from ssm_lib.viz.explore_app import (
    NO_SAMPLE,
    current_shape,
    origin_allowed,
    safe_export_path,
    write_export,
)
from ssm_lib.viz.explorer import (
    explorer_data,
    explorer_html,
    model_arrays,
    model_shape,
    write_explorer,
)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def inputs():
    return cohort_inputs()


# --------------------------------------------------------------------------- pure parts
def test_embedded_basis_gives_the_model_shape(inputs):
    """The page's data: mean + sum_k c_k basis_k equals model_shape(c) within the rounding
    (1e-3 mm per number), and a sample's first n sd scores give its n-mode reconstruction."""
    model = inputs["pca"]
    d = explorer_data(model, n_modes=3)
    mean = np.asarray(d["mean"]).reshape(-1, 4)
    basis = np.asarray(d["basis"]).reshape(len(d["basis"]), -1, 4)
    c = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(
        mean + np.tensordot(c, basis[:3], axes=1), model_shape(model, c), atol=5e-3
    )
    a = model_arrays(model)
    sd = np.asarray(d["scores_sd"])
    np.testing.assert_allclose(
        mean + np.tensordot(sd[2, :4], basis[:4], axes=1),
        model_shape(a, scores=a["scores"][2, :4]),
        atol=5e-3,
    )
    assert d["n_sliders"] == 3 and len(d["basis"]) == model.sizes["mode"]


def test_a_shape_of_a_few_modes_reads_only_their_components(inputs):
    """The figures draw a few modes of a model of N - 1: model_arrays(modes=k) holds the first
    k modes' components (views of the model's, not copies) and model_shape of a dataset takes
    only the modes it is given, its numpy peak a fraction of the components' bytes (they are
    the model's one array the size of the cohort); the shape is the one from all the arrays."""
    import tracemalloc

    model = inputs["pca"].copy()
    k = model.sizes["mode"]
    model = model.isel(mode=np.arange(k).repeat(20))  # 20 times the modes: a large model
    model = model.assign_coords(mode=np.arange(1, 20 * k + 1))
    comp = model["components"].values
    two = model_arrays(model, modes=2)
    assert two["components"].shape[0] == 2 and len(two["variance"]) == 20 * k
    assert np.shares_memory(two["components"], comp)
    whole = model_arrays(model)
    tracemalloc.start()
    got = model_shape(model, [1.0, -0.5])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 0.2 * comp.nbytes, peak / comp.nbytes
    np.testing.assert_array_equal(got, model_shape(whole, [1.0, -0.5]))
    with pytest.raises(ValueError, match="first 2 modes"):
        model_shape(two, [1.0, 0.0, 1.0])


def test_page_is_self_contained(inputs):
    """No external script or stylesheet: plotly.js and the data are inlined."""
    html = explorer_html(inputs["pca"])
    import re

    assert not re.search(r"<script[^>]*\ssrc=", html) and "<link " not in html
    assert len(html) > 3_000_000  # plotly.js itself is ~4.6 MB
    assert html.count('id="ssm-data"') == 1


def test_page_data_is_valid_json_when_an_ostium_error_is_infinite(inputs):
    """A reconstruction that loses an ostium has an infinite ostium error: the page's data
    must still be JSON (no Infinity), the value null; found by loading a real run's page."""
    import json
    import re

    recon = inputs["reconstruct"].copy(deep=True)
    recon["ostium_error"][0, 0] = np.inf
    html = explorer_html(inputs["pca"], reconstructions=recon)
    text = re.search(r'id="ssm-data"[^>]*>(.*?)</script>', html, re.S).group(1)
    data = json.loads(text.replace("<\\/", "</"))
    sid = str(recon["sample"].values[0])
    assert data["errors"]["values"]["ostium_error"][sid][0] is None


def test_current_shape_of_the_app(inputs):
    """The trame app's shape: sliders give model_shape(weights); a sample gives its
    reconstruction with n modes; the description says which."""
    a = model_arrays(inputs["pca"])
    s, text = current_shape(a, [0.0, 2.0])
    np.testing.assert_allclose(s, model_shape(a, [0.0, 2.0]))
    assert text == "PC2 +2.00 sd"
    s, text = current_shape(a, [1.0], "tube_02", 3)
    np.testing.assert_allclose(s, model_shape(a, scores=a["scores"][2, :3]))
    assert text == "sample tube_02: reconstruction with 3 modes"
    assert current_shape(a, [0.0], NO_SAMPLE, 3)[1] == "mean shape"


@pytest.mark.parametrize(
    "name",
    [
        "../x.vtp",
        "/tmp/x.vtp",
        "sub/x.vtp",
        "sub\\x.vtp",
        "..\\x.vtp",
        "C:x.vtp",
        "..",
        ".",
        "x.exe",
        "x",
        ".vtp",
        ".hidden.vtp",
        "",
        "   ",
        "x\x00.vtp",
        "a" * 300 + ".vtp",
    ],
)
def test_export_name_refuses_anything_but_a_bare_mesh_file_name(tmp_path, name):
    """A path (either separator), '..', an absolute path, a drive, a hidden name, another
    suffix or an empty name is refused with a one-line reason."""
    with pytest.raises(ValueError) as info:
        safe_export_path(tmp_path, name)
    assert "\n" not in str(info.value) and str(info.value)


def test_export_name_accepts_a_bare_name(tmp_path):
    assert safe_export_path(tmp_path, "shape.vtp") == tmp_path / "shape.vtp"
    assert safe_export_path(tmp_path, " PC1 +2sd.STL ") == tmp_path / "PC1 +2sd.STL"
    assert safe_export_path(tmp_path, "a.b.ply") == tmp_path / "a.b.ply"
    assert not any(tmp_path.iterdir())  # pure: nothing created


def test_export_never_overwrites_and_numbers_the_name(tmp_path):
    """The folder is created; an existing name gets the next free number; a refused name
    writes nothing."""
    out = tmp_path / "exports"
    assert write_export(out, "shape.vtp", b"one") == out.resolve() / "shape.vtp"
    assert write_export(out, "shape.vtp", b"two") == out.resolve() / "shape-1.vtp"
    assert write_export(out, "shape.vtp", b"three") == out.resolve() / "shape-2.vtp"
    assert (out / "shape.vtp").read_bytes() == b"one"
    assert (out / "shape-2.vtp").read_bytes() == b"three"
    with pytest.raises(ValueError):
        write_export(out, "../shape.vtp", b"x")
    assert sorted(p.name for p in tmp_path.rglob("*")) == [
        "exports",
        "shape-1.vtp",
        "shape-2.vtp",
        "shape.vtp",
    ]


def test_export_does_not_follow_a_symlink_planted_in_the_folder(tmp_path):
    """A symlink named like the export (to an existing file or dangling) is left alone: the
    bytes go into a new numbered file in the folder, the link's target is untouched."""
    out, outside = tmp_path / "exports", tmp_path / "outside"
    out.mkdir()
    outside.mkdir()
    victim = outside / "mesh.vtp"
    victim.write_bytes(b"precious")
    (out / "shape.vtp").symlink_to(victim)
    (out / "shape-1.vtp").symlink_to(outside / "new.vtp")  # dangling
    path = write_export(out, "shape.vtp", b"export")
    assert path == out.resolve() / "shape-2.vtp" and not path.is_symlink()
    assert path.read_bytes() == b"export"
    assert victim.read_bytes() == b"precious"
    assert sorted(p.name for p in outside.iterdir()) == ["mesh.vtp"]


def test_origin_rule():
    """Origin must be the page's own scheme://host:port, and that host the one served: a
    127.0.0.1 server does not take localhost (nor the reverse); a server on every interface
    takes any host name on its port whose Origin matches Host."""
    ok = "http://127.0.0.1:8080"
    assert origin_allowed(ok, "127.0.0.1:8080", "http", "127.0.0.1", 8080)
    for origin, host in [
        ("http://evil.example", "127.0.0.1:8080"),
        (None, "127.0.0.1:8080"),
        ("null", "127.0.0.1:8080"),
        (ok, None),
        (ok + "/x", "127.0.0.1:8080"),
        ("https://127.0.0.1:8080", "127.0.0.1:8080"),
        ("http://127.0.0.1:8081", "127.0.0.1:8080"),
        ("http://localhost:8080", "localhost:8080"),
        ("http://evil.example:8080", "evil.example:8080"),
        ("http://u@127.0.0.1:8080", "127.0.0.1:8080"),
    ]:
        assert not origin_allowed(origin, host, "http", "127.0.0.1", 8080), (origin, host)
    assert origin_allowed("http://localhost:8080", "localhost:8080", "http", "localhost", 8080)
    assert not origin_allowed(ok, "127.0.0.1:8080", "http", "localhost", 8080)
    assert origin_allowed("http://[::1]:8080", "[::1]:8080", "http", "::1", 8080)
    assert origin_allowed("http://lab-pc:8080", "lab-pc:8080", "http", "0.0.0.0", 8080)
    assert not origin_allowed("http://evil.example", "lab-pc:8080", "http", "0.0.0.0", 8080)
    assert not origin_allowed("http://lab-pc:9", "lab-pc:9", "http", "0.0.0.0", 8080)
    assert origin_allowed("https://lab-pc", "lab-pc", "https", "::", 443)


# --------------------------------------------------------------------------- browser
def _browser_or_skip():
    missing = []
    if not Path(CHROMIUM).exists():
        missing.append(f"{CHROMIUM} (apt-get install -y chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("the playwright Python package (pip install playwright)")
    if missing:
        reason = "browser tests need " + " and ".join(missing)
        if os.environ.get("SSM_REQUIRE_BROWSER") == "1":
            pytest.fail(reason + " (SSM_REQUIRE_BROWSER=1)")
        pytest.skip(reason)


@pytest.fixture(scope="module")
def browser():
    _browser_or_skip()
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="ssm-chromium-")
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            profile,
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1200, "height": 800},
        )
        try:
            yield ctx
        finally:
            ctx.close()
            shutil.rmtree(profile, ignore_errors=True)


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def _changed(a: bytes, b: bytes) -> float:
    """Fraction of pixels whose colour changed by more than 30 (sum over RGB)."""
    pa, pb = _pixels(a), _pixels(b)
    assert pa.shape == pb.shape
    return float((np.abs(pa - pb).sum(axis=-1) > 30).mean())


@pytest.fixture(scope="module")
def explorer_page(browser, inputs, tmp_path_factory):
    path = write_explorer(
        inputs["pca"],
        tmp_path_factory.mktemp("explorer") / "explorer.html",
        n_modes=3,
        reconstructions=inputs["reconstruct"],
        training=inputs["align"],
    )
    page = browser.new_page()
    messages = []
    page.on("console", lambda m: messages.append((m.type, m.text)))
    page.on("pageerror", lambda e: messages.append(("pageerror", str(e))))
    page.on("requestfailed", lambda r: messages.append(("requestfailed", r.url)))
    page.goto(path.as_uri())
    page.wait_for_function("window.ssmReady === true", timeout=30000)
    yield page, messages
    page.close()


def _render(page, action):
    """Do ``action`` and wait for the page to draw the new shape once more."""
    n = page.evaluate("window.ssmRenderCount")
    action()
    page.wait_for_function(f"window.ssmRenderCount > {n}", timeout=10000)
    page.wait_for_timeout(300)


def _pc1_to_plus_3(page) -> tuple[bytes, bytes]:
    """Move PC1's slider to +3 sd (keyboard End); the plot's pictures before and after."""
    plot = page.locator("#ssm-plot")
    before = plot.screenshot()

    def move():
        page.focus("#ssm-w0")
        page.keyboard.press("End")

    _render(page, move)
    return before, plot.screenshot()


def _reset(page):
    _render(page, lambda: page.get_by_role("button", name="mean", exact=True).click())


@pytest.mark.slow
def test_html_explorer_loads_from_file_without_errors(explorer_page, inputs):
    """From file:// the page renders the mean with no console error, no JS exception and no
    failed request; its marching-triangles contour has the same segments as VTK's contour of
    the same (rounded) mean shape."""
    import pyvista as pv

    page, messages = explorer_page
    _reset(page)
    bad = [m for m in messages if m[0] in ("error", "pageerror", "requestfailed")]
    assert bad == []
    assert page.inner_text("#ssm-status").startswith("mean shape")
    d = explorer_data(inputs["pca"])
    mean = np.asarray(d["mean"]).reshape(-1, 4)
    mesh = pv.PolyData.from_regular_faces(mean[:, :3], np.asarray(d["faces"]).reshape(-1, 3))
    mesh.point_data["gsdf"] = mean[:, 3]
    vtk_lines = mesh.contour([0.0], scalars="gsdf")
    c = page.evaluate("window.ssmContour")
    assert c["segments"] == vtk_lines.n_cells > 20
    js = np.c_[c["x"], c["y"], c["z"]].astype(float)
    js = js[np.isfinite(js).all(axis=1)]
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(np.asarray(vtk_lines.points)).query(js)
    assert dist.max() < 1e-3


@pytest.mark.slow
def test_html_slider_changes_the_surface(explorer_page, inputs):
    """Moving PC1's slider to +3 sd (keyboard End) redraws the surface (pixels differ) and the
    drawn shape is the model's at +3 sd."""
    page, _ = explorer_page
    _reset(page)
    before, after = _pc1_to_plus_3(page)
    assert page.inner_text("#ssm-status").startswith("PC1 +3.00 sd")
    assert _changed(before, after) > 0.01
    shape = np.asarray(page.evaluate("Array.from(window.ssmShape)")).reshape(-1, 4)
    np.testing.assert_allclose(shape, model_shape(inputs["pca"], [3.0]), atol=1e-2)


@pytest.mark.slow
def test_page_carries_its_shapes_packed(inputs):
    """The page's shapes and modes travel packed (_packed): the modes and the training shapes
    (each against the mean) as base64 int16 counts of 0.001 mm, the data's own rounding, and
    decoded they are the data's values (to float32's precision, which the mean they are added
    to has: 1.5e-5 mm at 200 mm); a value too far for int16 falls back to float32. The page's
    data is then under half the same values as JSON numbers of 3 decimals (8/3 characters a
    value, not about 7.5); the faces travel as base64 uint16."""
    import base64
    import json
    import re

    from ssm_lib.viz.explorer import _packed, _packed_indices

    training = inputs["align"]
    html = explorer_html(inputs["pca"], training=training)
    text = re.search(r'id="ssm-data"[^>]*>(.*?)</script>', html, re.S).group(1)
    packed = json.loads(text.replace("<\\/", "</"))
    data = explorer_data(inputs["pca"], training=training)

    def unpack(o, mean=None):
        if "f4" in o:
            return np.frombuffer(base64.b64decode(o["f4"]), dtype="<f4").astype(float)
        steps = np.frombuffer(base64.b64decode(o["i2"]), dtype="<i2") * o["step"]
        return steps + (mean if o.get("base") == "mean" else 0.0)

    mean = unpack(packed["mean"])
    np.testing.assert_allclose(mean, data["mean"], rtol=2**-23, atol=1e-6)
    assert len(packed["basis"]) == len(data["basis"]) > 0
    for got, want in zip(packed["basis"], data["basis"], strict=True):
        assert "i2" in got and got["step"] == 1e-3
        np.testing.assert_allclose(unpack(got), want, rtol=0, atol=1e-9)
    assert packed["training"].keys() == data["training"].keys()
    for sid, want in data["training"].items():
        got = packed["training"][sid]
        assert "i2" in got and got["base"] == "mean"
        np.testing.assert_allclose(unpack(got, mean), want, rtol=0, atol=2e-5)
    faces = np.frombuffer(base64.b64decode(packed["faces"]["u2"]), dtype="<u2")
    np.testing.assert_array_equal(faces, data["faces"])  # 16-bit: the grid has < 65,536 points
    plain = json.dumps(data, separators=(",", ":"))
    assert len(text) < 0.5 * len(plain), (len(text), len(plain))  # this small tube: 0.46
    wide = _packed_indices([0, 70_000])  # beyond 16 bits: int32
    assert np.frombuffer(base64.b64decode(wide["i4"]), dtype="<i4").tolist() == [0, 70_000]
    far = _packed([1.0, 40.0])  # 40 mm is 40,000 steps of 0.001 mm: float32
    assert set(far) == {"f4"}
    np.testing.assert_array_equal(unpack(far), [1.0, 40.0])


def test_shared_surface_page_opens_each_figure(browser, tmp_path):
    """Figures that share a surface page (stage 13's Figs. 3.9 to 3.19): a figure's own page
    opens the shared one at that figure, which draws it (its title, a WebGL canvas, no script
    error); the menu switches to the other figure and says so in the address."""
    import plotly.graph_objects as go

    from ssm_lib.viz.figures import _write_html

    rng = np.random.default_rng(1)
    p = rng.normal(size=(300, 3)).astype(np.float32)
    f = rng.integers(0, 300, (500, 3)).astype(np.uint16)

    def surface(title):
        mesh = go.Mesh3d(
            x=p[:, 0], y=p[:, 1], z=p[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2],
            intensity=rng.random(300),
        )  # fmt: skip
        return go.Figure([mesh], {"title": {"text": title}})

    records = {k: {"id": k, "title": k, "files": []} for k in ("fig_a", "fig_b")}
    _write_html(tmp_path, [(records[k], surface(f"title {k}")) for k in records])
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto((tmp_path / "fig_b.html").as_uri())
        page.wait_for_function("window.ssmShown === 'fig_b'", timeout=15000)
        page.wait_for_selector("#plot canvas", timeout=15000)
        assert page.url.endswith(f"{records['fig_b']['shared_html']}#fig_b")
        assert "title fig_b" in page.locator("#plot .gtitle").text_content()
        page.select_option("#pick", "fig_a")
        page.wait_for_function("window.ssmShown === 'fig_a'", timeout=15000)
        assert page.url.endswith("#fig_a")
        assert "title fig_a" in page.locator("#plot .gtitle").text_content()
        assert not errors, errors
    finally:
        page.close()


def test_html_sample_picker_shows_reconstructions(explorer_page, inputs):
    """Picking a sample and n shows its n-mode reconstruction (view changes, errors from the
    reconstruction entry in the status) and 'training shape' shows the aligned sample."""
    page, _ = explorer_page
    _reset(page)
    plot = page.locator("#ssm-plot")
    before = plot.screenshot()
    _render(page, lambda: page.select_option("#ssm-sample", "tube_05"))
    _render(page, lambda: page.select_option("#ssm-n", "2"))
    after = plot.screenshot()
    status = page.inner_text("#ssm-status")
    err = float(inputs["reconstruct"]["error_mean"].sel(sample="tube_05", n_modes=2))
    assert status.startswith(
        f"sample tube_05: reconstruction with 2 modes (mean error {err:.2f} mm"
    )
    assert _changed(before, after) > 0.01
    a = model_arrays(inputs["pca"])
    shape = np.asarray(page.evaluate("Array.from(window.ssmShape)")).reshape(-1, 4)
    np.testing.assert_allclose(shape, model_shape(a, scores=a["scores"][5, :2]), atol=1e-2)
    _render(page, lambda: page.select_option("#ssm-what", "training"))
    shape = np.asarray(page.evaluate("Array.from(window.ssmShape)")).reshape(-1, 4)
    want = inputs["align"]["shape"].sel(sample="tube_05").transpose("vertex", "feature").values
    np.testing.assert_allclose(shape, want, atol=1e-3)
    page.select_option("#ssm-what", "reconstruction")


# --------------------------------------------------------------------------- trame app
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(model, folder: Path):
    """Serve the trame explorer for ``model`` in a subprocess (tests/explore_app_server.py);
    yield (the page's URL with its secret, the export folder)."""
    model_path = folder / "model.nc"
    model.to_netcdf(model_path)
    export_dir = folder / "exports"
    port = _free_port()
    log = open(folder / "server.log", "w")  # noqa: SIM115  (open while the server runs)
    proc = subprocess.Popen(
        [
            sys.executable,
            str(HERE / "explore_app_server.py"),
            str(model_path),
            str(port),
            str(export_dir),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=folder,
    )
    url = None
    deadline = time.monotonic() + 180  # start-up (VTK, trame) is slow on a loaded shared machine
    try:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(
                    "the trame server exited: " + (folder / "server.log").read_text()[-2000:]
                )
            ready = [
                line
                for line in (folder / "server.log").read_text().splitlines()
                if line.startswith("ready ")
            ]
            try:
                if ready:
                    url = ready[0].split()[1]  # with ?secret=
                    with urllib.request.urlopen(url, timeout=2) as r:
                        if r.status == 200:
                            break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the trame server did not answer on port {port} in 180 s")
            time.sleep(0.3)
        yield url, export_dir
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@pytest.fixture(scope="module")
def trame_server(inputs, tmp_path_factory):
    _browser_or_skip()
    yield from _serve(inputs["pca"], tmp_path_factory.mktemp("trame"))


def _status(page) -> str:
    return page.inner_text("#ssm-status")


def _wait_status(page, text: str):
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(
            f"(e => !!e && e.textContent.includes({text!r}))"
            "(document.querySelector('#ssm-status'))",
            timeout=15000,
        )
    except PlaywrightTimeout:  # say what the page shows instead
        shown = page.evaluate("document.querySelector('#ssm-status')?.textContent")
        raise AssertionError(f"status never showed {text!r}; it shows {shown!r}") from None


def _open_app(browser, url: str, status: str):
    """A new page on the app, once its status says ``status`` and its view has drawn; and the
    list its JavaScript errors go into."""
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    _wait_status(page, status)
    page.wait_for_selector(".v-main img, .v-main canvas", timeout=15000)
    page.wait_for_timeout(1500)
    return page, errors


def _view_shot(page) -> bytes:
    return page.locator(".v-main").screenshot()


def _wait_view_change(page, before: bytes, timeout: float = 60.0) -> bytes:
    """The remote view's image arrives after the state: poll until it differs. The server renders
    off-screen on a machine another test may be loading (CI, two xdist workers), so the image can
    arrive many seconds late; the poll returns as soon as it has."""
    deadline = time.monotonic() + timeout
    while True:
        shot = _view_shot(page)
        if _changed(before, shot) > 0.01 or time.monotonic() > deadline:
            return shot
        page.wait_for_timeout(250)


@pytest.mark.slow
def test_trame_app_slider_reaches_server_and_changes_view(browser, trame_server, inputs):
    """The app serves its page on 127.0.0.1 (its URL carries the launch secret); a slider moved in the browser reaches the server
    (the server-written status says PC1 +3.00 sd and counts one more update) and the rendered
    image changes; a preset and the sample picker do too; 'export VTP' writes the shown shape
    with its gsdf field."""
    import pyvista as pv

    url, export_dir = trame_server
    page, errors = _open_app(browser, url, "mean shape")
    before = _view_shot(page)
    n_before = int(_status(page).rsplit("updates", 1)[1])

    page.locator(".ssm-slider-0 [role=slider]").focus()
    page.keyboard.press("End")
    _wait_status(page, "PC1 +3.00 sd")
    assert int(_status(page).rsplit("updates", 1)[1]) > n_before
    after = _wait_view_change(page, before)
    assert _changed(before, after) > 0.01

    page.get_by_role("button", name="PC2 -2 sd").click()
    _wait_status(page, "PC2 -2.00 sd")
    assert "PC1" not in _status(page)

    page.locator(".ssm-sample").click()
    page.get_by_role("option", name="tube_04").click()
    _wait_status(page, "sample tube_04: reconstruction with 7 modes")

    page.get_by_role("button", name="export VTP").click()
    _wait_status(page, "wrote")
    export = Path(_status(page).split("wrote ", 1)[1].split(" | ")[0])
    assert export.parent == export_dir.resolve() and export.name.startswith("explorer_shape")
    mesh = pv.read(export)
    a = model_arrays(inputs["pca"])
    want = model_shape(a, scores=a["scores"][4])
    np.testing.assert_allclose(mesh.points, want[:, :3], atol=1e-4)
    np.testing.assert_allclose(mesh.point_data["gsdf"], want[:, 3], atol=1e-6)
    assert errors == []
    page.close()


@pytest.mark.slow
def test_trame_export_refuses_paths_and_writes_only_into_the_export_folder(
    browser, trame_server, tmp_path
):
    """Names typed in the page that are paths ('..', absolute) are refused in the status and
    nothing is written; a bare name lands in the export folder, a second time numbered."""
    url, export_dir = trame_server
    page = browser.new_page()
    page.goto(url)
    _wait_status(page, "updates")
    field = page.locator(".ssm-export-name input")
    button = page.get_by_role("button", name="export VTP")
    outside = tmp_path / "abs.vtp"
    up = export_dir.parent / "escaped.vtp"
    for name in ["../escaped.vtp", str(outside), "sub/x.vtp", "x.exe"]:
        field.fill(name)
        button.click()
        _wait_status(page, f"export refused: '{name[:40]}")  # names (the start of) the name
        assert not outside.exists() and not up.exists()
        assert not (export_dir / "sub").exists()
    field.fill("bare.vtp")
    button.click()
    _wait_status(page, "bare.vtp |")
    assert (export_dir / "bare.vtp").is_file()
    button.click()
    _wait_status(page, "bare-1.vtp |")
    assert (export_dir / "bare-1.vtp").is_file()
    page.close()


def _wslink_hello(
    page_url: str, origin: str | None, secret: str | None = None, host: str | None = None
) -> tuple[int, dict | None]:
    """Open the app's websocket as a raw client sending this ``Origin`` (and ``Host``): the
    refused handshake's HTTP status and None, or 101 and the server's reply to wslink's login
    (``wslink.hello`` with ``secret``; no login without one)."""
    import asyncio

    import aiohttp
    import msgpack
    from wslink.chunking import UnChunker, generate_chunks

    split = urllib.parse.urlsplit(page_url)
    ws_url = f"ws://{split.netloc}/ws"
    headers = {"Host": host} if host else {}

    async def go():
        async with aiohttp.ClientSession() as session:
            try:
                ws = await session.ws_connect(
                    ws_url,
                    origin=origin,
                    headers=headers,
                    timeout=aiohttp.ClientWSTimeout(ws_close=5),
                )
            except aiohttp.WSServerHandshakeError as exc:
                return exc.status, None
            async with ws:
                if secret is None:
                    return 101, None
                hello = msgpack.packb(
                    {
                        "wslink": "1.0",
                        "id": "system:c0:0",
                        "method": "wslink.hello",
                        "args": [{"secret": secret}],
                        "kwargs": {},
                    }
                )
                for chunk in generate_chunks(hello, 0):
                    await ws.send_bytes(chunk)
                unchunk = UnChunker()
                unchunk.set_max_message_size(1 << 24)
                while True:
                    msg = await ws.receive(timeout=10)
                    assert msg.type == aiohttp.WSMsgType.BINARY, msg
                    reply = unchunk.process_chunk(msg.data)
                    if reply is not None and reply.get("id") == "system:c0:0":
                        return 101, reply

    # in a thread of its own: playwright's sync API keeps an event loop running in this one
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, go()).result()


@pytest.mark.slow
def test_trame_websocket_refuses_other_origins(trame_server):
    """The handshake is refused (HTTP 403) for another site's Origin, for another name, port or
    scheme of this server, for a missing Origin and for a DNS-rebinding page (Host and Origin
    both evil.example); the page's own origin is accepted."""
    url, _ = trame_server
    split = urllib.parse.urlsplit(url)
    own = f"http://{split.netloc}"
    port = split.port
    for origin, host in [
        ("http://evil.example", None),
        ("null", None),
        (None, None),
        (f"http://localhost:{port}", None),
        (f"http://127.0.0.1:{port + 1}", None),
        (f"https://127.0.0.1:{port}", None),
        (f"http://evil.example:{port}", f"evil.example:{port}"),
    ]:
        assert _wslink_hello(url, origin, host=host) == (403, None), (origin, host)
    assert _wslink_hello(url, own) == (101, None)


@pytest.mark.slow
def test_trame_websocket_login_needs_the_launch_secret(trame_server):
    """From the page's own origin, wslink's login with trame's default secret or none is
    refused; the secret of this launch (in the page's URL) logs in."""
    url, _ = trame_server
    own = "http://" + urllib.parse.urlsplit(url).netloc
    secret = urllib.parse.parse_qs(urllib.parse.urlsplit(url).query)["secret"][0]
    assert len(secret) >= 32 and secret != "wslink-secret"
    for wrong in ["wslink-secret", ""]:
        status, reply = _wslink_hello(url, own, wrong)
        assert status == 101 and "result" not in reply
        assert "Authentication failed" in reply["error"]["message"]
    status, reply = _wslink_hello(url, own, secret)
    assert status == 101 and reply["result"]["clientID"]


# --------------------------------------------------------------------------- whole-aorta model
@pytest.fixture(scope="module")
def whole():
    from figure_fixtures import whole_inputs

    return whole_inputs()


def test_the_apps_whole_surface_is_the_model_point(whole):
    """The trame app's whole surface (pure parts, no server): at the mean and at PC1 +2 sd it
    is one manifold surface open at its 5 ends (root, descending end, 3 vessels) with no
    crossing triangles, labelled parent + 3 vessels, and its vessel ends sit on the model's
    own vessel rows (each end ring: on the circle of the last radius round the last centerline
    point, in the plane perpendicular to the last segment, to 1e-6 mm)."""
    from ssm_lib.geometry.mesh import boundary_loops
    from ssm_lib.shape.generate import whole_problems
    from ssm_lib.shape.model import ShapeModel
    from ssm_lib.viz.explore_app import current_scores, vessel_rows, whole_shape
    from ssm_lib.viz.explorer import vessel_arrays

    ds = whole["pca"]
    a, va = model_arrays(ds), vessel_arrays(ds)
    model = ShapeModel.from_dataset(ds)
    for w in ([], [2.0]):
        sc, _ = current_scores(a, w)
        rows = vessel_rows(va, sc)
        np.testing.assert_allclose(rows, model.generate(w)[model.n_parent_ :], atol=1e-9)
        surf = whole_shape(a, va, sc, int(ds.attrs["n_xi"]))
        assert whole_problems(surf, 5) == []
        assert sorted(np.unique(surf.cell_data["label"])) == [0, 1, 2, 3]
        pts = np.asarray(surf.points)
        loops = [pts[lp.point_ids] for lp in boundary_loops(surf)]
        for tube in rows.reshape(3, -1, 4):
            tip, r = tube[-1, :3], tube[-1, 3]
            axis = (tip - tube[-2, :3]) / np.linalg.norm(tip - tube[-2, :3])
            end = min(loops, key=lambda q: np.linalg.norm(q.mean(axis=0) - tip))
            np.testing.assert_allclose(np.linalg.norm(end - tip, axis=1), r, atol=1e-6)
            np.testing.assert_allclose((end - tip) @ axis, 0.0, atol=1e-6)


@pytest.fixture(scope="module")
def whole_server(whole, tmp_path_factory):
    _browser_or_skip()
    yield from _serve(whole["pca"], tmp_path_factory.mktemp("trame-whole"))


@pytest.mark.slow
def test_trame_app_shows_the_whole_aorta(browser, whole_server, whole):
    """With a whole-aorta model the app shows the whole surface (status "whole aorta"); a
    slider rebuilds it (the view changes) and shows its morphometrics; the switch turns it off (the parent coloured by
    GSDF: the view changes, the status drops "whole aorta"); the exported VTP is the whole
    surface of the shown model point, labelled parent + 3 vessels, open at 5 ends."""
    import pyvista as pv

    from ssm_lib.geometry.mesh import boundary_loops
    from ssm_lib.viz.explore_app import current_scores, whole_shape
    from ssm_lib.viz.explorer import vessel_arrays

    url, export_dir = whole_server
    page, errors = _open_app(browser, url, "mean shape | whole aorta")
    before = _view_shot(page)

    page.get_by_role("button", name="PC1 +2 sd").click()
    _wait_status(page, "PC1 +2.00 sd | whole aorta")
    moved = _wait_view_change(page, before)
    assert _changed(before, moved) > 0.01
    # the shape on screen in clinical terms, against the mean's (a change beside each value)
    shown = page.inner_text("#ssm-metrics")
    assert "arch height" in shown and "mm (" in shown, shown

    page.get_by_role("button", name="export VTP").click()
    _wait_status(page, "wrote")
    export = Path(_status(page).split("wrote ", 1)[1].split(" | ")[0])
    assert export.parent == export_dir.resolve()
    mesh = pv.read(export)
    ds = whole["pca"]
    a = model_arrays(ds)
    want = whole_shape(a, vessel_arrays(ds), current_scores(a, [2.0])[0], int(ds.attrs["n_xi"]))
    np.testing.assert_allclose(mesh.points, want.points, atol=1e-4)
    assert sorted(np.unique(mesh.cell_data["label"])) == [0, 1, 2, 3]
    assert len(boundary_loops(mesh)) == 5

    page.locator(".ssm-whole input").click()
    _wait_status(page, "PC1 +2.00 sd | updates")
    assert "whole aorta" not in _status(page)
    parent = _wait_view_change(page, moved)
    assert _changed(moved, parent) > 0.01
    assert errors == []
    page.close()


@pytest.mark.slow
def test_html_explorer_draws_the_vessels_and_moves_them(browser, whole, tmp_path):
    """The HTML page of a whole-aorta model draws one line per head vessel (plotly traces named
    BCA, LCCA, LSA); PC1 at +3 sd moves them to the model's vessel centerlines at +3 sd
    (0.01 mm, the page's rounding) and the picture changes."""
    from ssm_lib.shape.model import ShapeModel

    ds = whole["pca"]
    path = write_explorer(ds, tmp_path / "explorer.html", n_modes=3)
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(path.as_uri())
    page.wait_for_function("window.ssmReady === true", timeout=30000)
    _reset(page)
    names = page.evaluate(
        "Array.from(document.getElementById('ssm-plot').data).map(t => t.name || '')"
    )
    assert names[2:5] == ["BCA", "LCCA", "LSA"]
    before, after = _pc1_to_plus_3(page)
    model = ShapeModel.from_dataset(ds)
    want = model.generate([3.0])[model.n_parent_ :]
    drawn = np.asarray(page.evaluate("Array.from(window.ssmVessels)")).reshape(-1, 4)
    np.testing.assert_allclose(drawn, want, atol=1e-2)
    line = page.evaluate("document.getElementById('ssm-plot').data[4].x")
    np.testing.assert_allclose(line, want[-len(line) :, 0], atol=1e-2)
    assert _changed(before, after) > 0.01
    assert errors == []
    page.close()
