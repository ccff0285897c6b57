"""Seeing the result: offscreen renders and MP4, the HTML report, the browser preview.

One small index (30 range-of-motion poses, default layout) and one short noisy take are built once
for the module; every test reads them.

Renders need a headless OpenGL (Mesa's EGL) and the preview page a Chromium: system packages, not
pip's. Where one is missing its tests skip, saying which, unless ``CI`` or ``LGI_REQUIRE_RASTER``
is set (``.ci/run`` installs both and sets it): then they fail.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from lgi_gpu.cli.main import main, save_result

FRAMES = 8
@pytest.fixture(scope="module")
def small_take(tmp_path_factory):
    """(folder, index, take, LGI result): the index and take files written to the folder."""
    from lgi_gpu.core.index import save_index
    from lgi_gpu.core.pipeline import build_index, solve
    from lgi_gpu.datasets.ict import load_embedded_take, make_rom_dataset
    from lgi_gpu.datasets.layouts import default_layout
    from lgi_gpu.io.markers import write_markers
    from lgi_gpu.viz.methods import embedded_take

    folder = tmp_path_factory.mktemp("viz")
    dataset = make_rom_dataset(load_embedded_take("alex_rom_3").weights, n_poses=30)
    index = build_index(dataset, default_layout(dataset), log=None)
    save_index(index, folder / "index.npz")
    take = embedded_take(index, "S07-001", frames=FRAMES, start=200)
    write_markers(folder / "markers.npz", take.markers, index.bundle_names)
    np.savez(folder / "truth.npz", vertices=take.truth.astype(np.float32))
    result = solve(index, take.markers)
    save_result(folder / "result.npz", result, index)
    return folder, index, take, result


def _not_blank(image: np.ndarray) -> None:
    """A rendered face: many pixels differ from the background, with real shading."""
    background = image[2, 2].astype(int)
    differs = np.abs(image.astype(int) - background).sum(axis=2) > 30
    assert differs.mean() > 0.15, f"only {100 * differs.mean():.1f}% of the pixels differ from the background"
    face = image[differs].astype(float)
    assert face.std() > 10, f"the face is flat: pixel std {face.std():.1f}"


# ------------------------------------------------------------------------------------------ render

def test_render_face_is_upright_lit_and_framed(small_take, egl):
    from lgi_gpu.viz.render import MeshRenderer, default_camera

    _, index, take, _ = small_take
    neutral = np.asarray(index.neutral)
    region = index.marker_region
    centre_y = 0.5 * (neutral[:region, 1].min() + neutral[:region, 1].max())
    # Upper half of the face red, lower half blue: red must come out at the top of the image.
    colours = np.where((neutral[:, 1] > centre_y)[:, None], [0.9, 0.1, 0.1], [0.1, 0.1, 0.9]).astype(np.float32)
    with MeshRenderer(index.triangles, width=160, height=192, supersample=1) as renderer:
        camera = default_camera(index, region, renderer.aspect)
        image = renderer.render(neutral, camera, colors=colours).astype(int)
        shaded = renderer.render(take.truth[0], camera)
    red = (image[..., 0] > image[..., 2] + 40)
    blue = (image[..., 2] > image[..., 0] + 40)
    rows = np.arange(image.shape[0])[:, None]
    assert red.sum() > 500 and blue.sum() > 500
    assert (rows * red).sum() / red.sum() < (rows * blue).sum() / blue.sum(), "the face is upside down"
    # Framed: the narrow face fills the middle of the image and does not touch its left/right edges.
    cols = np.flatnonzero((red | blue).any(axis=0))
    assert cols.min() > 2 and cols.max() < image.shape[1] - 3
    assert abs(0.5 * (cols.min() + cols.max()) - image.shape[1] / 2) < 0.1 * image.shape[1]
    _not_blank(shaded)


def test_lgi_render_writes_png_frames_and_mp4(small_take, tmp_path, egl):
    import cv2

    folder, index, take, _ = small_take
    out = tmp_path / "render"
    code = main(["render", "--index", str(folder / "index.npz"), "--result", str(folder / "result.npz"),
                 "--markers", str(folder / "markers.npz"), "--truth", str(folder / "truth.npz"), "--heatmap",
                 "--show-truth", "--frames", "0:6", "--width", "160", "--height", "192", "--supersample", "1",
                 "--out", str(out)])
    assert code == 0
    pngs = sorted(out.glob("frame_*.png"))
    assert [p.name for p in pngs] == [f"frame_{f:05d}.png" for f in range(6)]
    image = cv2.imread(str(pngs[3]))[..., ::-1]
    assert image.shape[1] > 2 * 160  # LGI and truth panels and the colour bar
    _not_blank(image)
    # The heatmap panel is coloured (warm), the truth panel is skin: they differ.
    left, right = image[:, :160], image[:, 164:324]
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 2
    video = cv2.VideoCapture(str(out / "take.mp4"))
    try:
        assert video.isOpened()
        assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
        count = 0
        while True:
            ok, frame = video.read()
            if not ok:
                break
            assert frame.shape[:2] == image.shape[:2]
            count += 1
        assert count == 6
    finally:
        video.release()


def test_lgi_render_rejects_bad_inputs(small_take, tmp_path, capsys):
    folder, _, _, _ = small_take
    base = ["render", "--index", str(folder / "index.npz"), "--out", str(tmp_path / "r")]
    assert main(base + ["--result", str(tmp_path / "missing.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(base + ["--result", str(folder / "result.npz"), "--heatmap"]) == 2
    assert "ground truth" in capsys.readouterr().err
    assert main(base + ["--result", str(folder / "result.npz"), "--frames", "50:60"]) == 2
    assert "selects no frame" in capsys.readouterr().err
    # A .npy array or a pickle under an .npz name is called what it is not (np.load would return an array
    # for the one and suggest loading the other unsafely).
    not_npz = tmp_path / "array.npz"
    with open(not_npz, "wb") as stream:
        np.save(stream, np.zeros((FRAMES, 3, 3)))
    assert main(base + ["--result", str(not_npz)]) == 2
    assert "not an lgi result (not an NPZ archive)" in capsys.readouterr().err
    assert main(base + ["--result", str(folder / "result.npz"), "--truth", str(not_npz), "--heatmap"]) == 2
    assert "not a ground-truth NPZ (not an NPZ archive)" in capsys.readouterr().err


def test_read_truth_takes_vertices_or_the_only_member_and_refuses_the_rest(tmp_path):
    from lgi_gpu.viz.render import read_truth

    vertices = np.arange(24, dtype=np.float32).reshape(2, 4, 3)
    np.savez(tmp_path / "named.npz", vertices=vertices, other=np.zeros(2))
    np.savez(tmp_path / "only.npz", truth=vertices)
    for name in ("named.npz", "only.npz"):
        np.testing.assert_array_equal(read_truth(tmp_path / name), vertices)
    np.savez(tmp_path / "two.npz", a=vertices, b=vertices)
    with pytest.raises(ValueError, match=r"two\.npz: a ground-truth NPZ needs a 'vertices' member"):
        read_truth(tmp_path / "two.npz")
    np.savez(tmp_path / "flat.npz", vertices=vertices.reshape(2, 12))
    with pytest.raises(ValueError, match=r"flat\.npz: ground truth must be finite \(F, V, 3\)"):
        read_truth(tmp_path / "flat.npz")
    bad = vertices.copy()
    bad[1, 2, 0] = np.nan
    np.savez(tmp_path / "nan.npz", vertices=bad)
    with pytest.raises(ValueError, match=r"nan\.npz: ground truth must be finite"):
        read_truth(tmp_path / "nan.npz")
    with pytest.raises(ValueError, match="does not exist"):
        read_truth(tmp_path / "missing.npz")


# ------------------------------------------------------------------------------------------ report

def test_lgi_report_html_has_every_method_and_embedded_images(small_take, tmp_path, egl):
    import base64
    import json
    from html.parser import HTMLParser

    folder, _, _, _ = small_take
    out = tmp_path / "report"
    assert main(["report", "--index", str(folder / "index.npz"), "--frames", "6", "--start", "300", "--worst", "1",
                 "--backend", "numpy", "--out", str(out), "--quiet"]) == 0
    text = (out / "report.html").read_text(encoding="utf-8")

    class Page(HTMLParser):
        def __init__(self):
            super().__init__()
            self.rows, self.images, self.tables, self.links = [], [], [], []

        def handle_starttag(self, tag, attrs):
            attrs = dict(attrs)
            if tag == "tr" and "data-method" in attrs:
                self.rows.append(attrs["data-method"])
            if tag == "img":
                self.images.append(attrs)
            if tag == "table":
                self.tables.append(attrs.get("id"))
            for key in ("src", "href"):
                if key in attrs and not attrs[key].startswith("data:"):
                    self.links.append(attrs[key])

    page = Page()
    page.feed(text)
    assert page.rows == ["lgi", "blendshape-dataset", "blendshape-ict", "rbf", "truth"]
    assert {"results", "index-stats", "shape-usage", "tet-usage"} <= set(page.tables)
    assert page.links == [], f"the report must be self-contained, links to {page.links}"
    ids = [i.get("id") for i in page.images]
    assert "error-plot" in ids and "index-plot" in ids
    heatmaps = [i for i in page.images if i.get("class") == "heatmap"]
    assert len(heatmaps) == 1
    for image in page.images:
        payload = base64.b64decode(image["src"].split(",", 1)[1])
        assert payload[:8] == b"\x89PNG\r\n\x1a\n" and len(payload) > 2000
    for header in ("mean (mm)", "p95 (mm)", "max (mm)", "bundle residual max (mm)", "jitter", "frames/s"):
        assert header in text
    metrics = json.loads((out / "metrics.json").read_text())
    rows = {r["key"]: r for r in metrics["rows"]}
    assert set(rows) == {"lgi", "blendshape-dataset", "blendshape-ict", "rbf"}
    # The default solve misses its noisy markers (0.5 mm per axis, 1 mm in depth) by about that noise.
    assert 0.2 < rows["lgi"]["residual_mean"] < 2.0
    assert all(0 < r["mean"] <= r["p95"] <= r["max"] for r in rows.values())


def test_index_statistics_count_every_choice(small_take):
    from lgi_gpu.core.pipeline import SolveParams, solve
    from lgi_gpu.viz.report import index_statistics

    _, index, take, _ = small_take
    result = solve(index, take.markers, params=SolveParams(method="paper"))  # the statistics of the paper's tets
    stats = index_statistics(index, result)
    assert stats["tet_counts"].sum() == stats["choices"] == int(result.present.sum())
    assert stats["tet_counts"].shape == (index.n_simplices,)
    assert np.isclose(stats["shape_weight"].sum(), result.present.sum())
    assert (stats["distinct_per_bundle"] <= stats["tets_per_bundle"]).all()


# ------------------------------------------------------------------------------------------ preview

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--enable-unsafe-swiftshader"]
SCREENSHOT_COPY = "/tmp/lgi_viz_screenshots"


@pytest.fixture(scope="module")
def preview(small_take):
    """A running preview server on a free loopback port, every method solved."""
    from lgi_gpu.viz.preview import PreviewServer, PreviewSession

    _, index, take, result = small_take
    session = PreviewSession(index, take.markers, truth=take.truth, name=take.name, fps=take.fps,
                             solved={"lgi": result.vertices}, backend="auto")
    server = PreviewServer(session, port=0, max_idle=300).start()
    try:
        assert session.wait(120), "the baselines did not finish"
        assert set(session.status.values()) == {"ready"}, session.errors
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def browser(missing_component):
    if not os.path.exists(CHROMIUM):
        missing_component("Chromium", f"{CHROMIUM} is missing", "chromium fonts-dejavu-core")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


def _screenshot(page, path):
    import shutil
    from pathlib import Path

    page.screenshot(path=str(path))
    Path(SCREENSHOT_COPY).mkdir(parents=True, exist_ok=True)
    shutil.copy(path, Path(SCREENSHOT_COPY) / Path(path).name)
    import cv2

    return cv2.imread(str(path)).astype(int)


def _vertices(page):
    values = page.evaluate("window.lgiPreview.currentVertices()")
    assert values is not None
    return np.array(values, dtype=np.float32).reshape(-1, 3)


def test_preview_page_plays_switches_and_follows_a_dragged_marker(preview, browser, small_take, tmp_path):
    _, index, take, result = small_take
    page = browser.new_page(viewport={"width": 1000, "height": 760})
    errors = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        page.goto(preview.url)
        page.wait_for_function("window.lgiPreview && window.lgiPreview.ready", timeout=30000)
        first = _screenshot(page, tmp_path / "preview_loaded.png")
        canvas = first[100:700, 200:800]
        assert (np.abs(canvas - canvas[5, 5]).sum(axis=2) > 30).mean() > 0.15, "the face is not drawn"
        # What is drawn is the server's LGI frame 0.
        assert np.allclose(_vertices(page), result.vertices[0], atol=1e-5)

        # Play: frames advance; pause stops them.
        page.click("#play")
        page.wait_for_function("window.lgiPreview.frame >= 3", timeout=20000)
        page.click("#play")
        assert not page.evaluate("window.lgiPreview.playing")
        # Scrub with the keyboard and the slider.
        page.evaluate("window.lgiPreview.setFrame(2)")
        page.keyboard.press("ArrowRight")
        assert page.evaluate("window.lgiPreview.frame") == 3
        page.locator("#scrub").fill("5")
        assert page.evaluate("window.lgiPreview.frame") == 5
        page.wait_for_function("window.lgiPreview.ready", timeout=10000)
        assert np.allclose(_vertices(page), result.vertices[5], atol=1e-5)

        # Switch to a baseline and to ground truth.
        page.select_option("#method", "rbf")
        page.wait_for_function("window.lgiPreview.ready && window.lgiPreview.state.method === 'rbf'", timeout=10000)
        assert np.allclose(_vertices(page), preview.session.vertices["rbf"][5], atol=1e-5)
        page.select_option("#method", "truth")
        page.wait_for_function("window.lgiPreview.ready", timeout=10000)
        assert np.allclose(_vertices(page), take.truth[5], atol=1e-4)
        page.select_option("#method", "lgi")
        page.check("#show-heatmap")
        page.wait_for_function("window.lgiPreview.ready", timeout=10000)
        heat = _screenshot(page, tmp_path / "preview_heatmap.png")
        assert page.is_visible("#legend")

        # Drag a visible marker (the frontmost present one) 40 px right: the frame is re-solved.
        markers = take.markers[5]
        j = int(np.nanargmax(np.where(np.isnan(markers[:, 2]), -np.inf, markers[:, 2])))
        x, y, _ = page.evaluate(f"window.lgiPreview.markerScreen({j})")
        box = page.locator("#canvas").bounding_box()
        before = _vertices(page)
        page.mouse.move(box["x"] + x, box["y"] + y)
        page.mouse.down()
        for k in range(1, 5):
            page.mouse.move(box["x"] + x + 10 * k, box["y"] + y)
        page.mouse.up()
        page.wait_for_function("window.lgiPreview.solves > 0 && !window.lgiPreview.busy", timeout=30000)
        page.wait_for_function("window.lgiPreview.state.dirty === false", timeout=10000)
        after = _vertices(page)
        moved = np.linalg.norm(after - before, axis=1)
        assert moved.max() > 0.1, f"the mesh did not follow the marker (max move {moved.max():.4f} cm)"
        assert "edited" in page.inner_text("#frame-label")
        dragged = _screenshot(page, tmp_path / "preview_dragged.png")
        assert np.abs(dragged - heat).sum(axis=2).astype(bool).mean() > 0.001, "the picture did not change"
        # The dragged marker went where the pointer went, and the surface passes through it (LGI).
        edited = np.array(page.evaluate("Array.from(window.lgiPreview.state.edits[5].markers)")).reshape(-1, 3)
        assert np.linalg.norm(edited[j] - markers[j]) > 0.1
        from lgi_gpu.viz.methods import index_layout

        surface = index_layout(index).positions(after.astype(np.float64))
        assert np.linalg.norm(surface[j] - edited[j]) < 1e-3
        # Reset frame restores the solved take.
        page.click("#reset-frame")
        page.wait_for_function("window.lgiPreview.state.dirty === false", timeout=10000)
        assert np.allclose(_vertices(page), result.vertices[5], atol=1e-5)
        assert errors == []
    finally:
        page.close()


def test_preview_api_solves_and_validates(preview, small_take):
    import json
    import urllib.error
    import urllib.request

    from lgi_gpu.core.pipeline import SolveParams, solve

    _, index, take, _ = small_take

    def post(path, payload, raw=None):
        data = raw if raw is not None else json.dumps(payload).encode()
        request = urllib.request.Request(preview.url + path.lstrip("/"), data=data, method="POST",
                                         headers={"Content-Type": "application/json"})
        return urllib.request.urlopen(request, timeout=60)

    markers = [None if np.isnan(p).any() else [float(c) for c in p] for p in take.markers[2]]
    with post("/api/solve", {"frame": 2, "method": "lgi", "markers": markers}) as response:
        vertices = np.frombuffer(response.read(), dtype=np.float32).reshape(-1, 3)
        assert float(response.headers["X-Solve-Seconds"]) > 0
    expected = solve(index, take.markers[2:3], backend="auto", params=SolveParams(noise_mm=(0.0, 0.0))).vertices[0]
    assert np.allclose(vertices, expected, atol=1e-5)
    with urllib.request.urlopen(preview.url + "api/frames?method=lgi&start=0&count=2", timeout=10) as response:
        assert len(response.read()) == 2 * index.n_vertices * 3 * 4
    for path, payload, raw, status in [
        ("/api/solve", {"frame": 99, "method": "lgi", "markers": markers}, None, 400),
        ("/api/solve", {"frame": 2, "method": "lgi", "markers": markers[:3]}, None, 400),
        ("/api/solve", {"frame": 2, "method": "truth", "markers": markers}, None, 400),
        ("/api/solve", None, b"not json", 400),
        ("/api/nothing", {}, None, 404),
    ]:
        with pytest.raises(urllib.error.HTTPError) as caught:
            post(path, payload, raw)
        with caught.value:  # an HTTPError holds the response open
            assert caught.value.code == status, (path, caught.value.read())
    with pytest.raises(urllib.error.HTTPError) as caught:
        urllib.request.urlopen(preview.url + "api/frames?method=nope&start=0&count=1", timeout=10)
    with caught.value:
        assert caught.value.code == 404
    # A body over the cap is refused from its Content-Length, before it is read.
    import http.client

    connection = http.client.HTTPConnection("127.0.0.1", preview.port, timeout=10)
    try:
        connection.putrequest("POST", "/api/solve")
        connection.putheader("Content-Length", str(64 * 1024 * 1024))
        connection.endheaders()
        assert connection.getresponse().status == 413
    finally:
        connection.close()


def test_preview_server_is_loopback_only_and_stops_when_asked(small_take):
    import urllib.request

    from lgi_gpu.viz.preview import PreviewServer, PreviewSession

    _, index, take, result = small_take
    session = PreviewSession(index, take.markers, methods=("lgi",), solved={"lgi": result.vertices})
    with pytest.raises(ValueError, match="loopback"):
        PreviewServer(session, host="0.0.0.0", port=0)
    server = PreviewServer(session, port=0).start()
    request = urllib.request.Request(server.url + "api/shutdown", data=b"", method="POST")
    with urllib.request.urlopen(request, timeout=10) as response:
        assert json_ok(response.read())
    assert server.wait(10), "the server did not stop"
    with pytest.raises(OSError):
        urllib.request.urlopen(server.url + "api/meta", timeout=2)
    # And by itself once idle.
    idle = PreviewServer(session, port=0, max_idle=0.5).start()
    assert idle.wait(10), "the idle server did not stop"


def json_ok(body: bytes) -> bool:
    import json

    return json.loads(body) == {"stopping": True}


def test_lgi_preview_command_serves_until_idle(small_take, capsys):
    folder, _, _, _ = small_take
    # No browser connects: the server stops by itself after a second without a request.
    assert main(["preview", "--index", str(folder / "index.npz"), "--frames", "4", "--no-baselines",
                 "--port", "0", "--max-idle", "1", "--backend", "numpy"]) == 0
    out = capsys.readouterr().out
    assert "LGI preview of S07-001 (4 frames) at http://127.0.0.1:" in out and "preview stopped" in out
    with pytest.raises(SystemExit):  # argparse refuses a non-loopback host
        main(["preview", "--index", str(folder / "index.npz"), "--host", "0.0.0.0"])
    assert "invalid choice: '0.0.0.0'" in capsys.readouterr().err
