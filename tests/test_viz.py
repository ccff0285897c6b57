"""Seeing the result: offscreen renders and MP4, the HTML report, the browser preview.

One small index (30 range-of-motion poses, default layout) and one short noisy take are built once
for the module; every test reads them.
"""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.cli import main, save_result

FRAMES = 8


@pytest.fixture(scope="module")
def small_take(tmp_path_factory):
    """(folder, index, take, LGI result): the index and take files written to the folder."""
    from lgi_gpu.ict import load_embedded_take, make_rom_dataset
    from lgi_gpu.index import save_index
    from lgi_gpu.layouts import default_layout
    from lgi_gpu.markers import write_markers
    from lgi_gpu.pipeline import build_index, solve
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

def test_render_face_is_upright_lit_and_framed(small_take):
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


def test_lgi_render_writes_png_frames_and_mp4(small_take, tmp_path):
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


# ------------------------------------------------------------------------------------------ report

def test_lgi_report_html_has_every_method_and_embedded_images(small_take, tmp_path):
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
    # LGI interpolates its markers; the fits do not.
    assert rows["lgi"]["residual_max"] < 1e-3 < rows["blendshape-dataset"]["residual_max"]
    assert all(0 < r["mean"] <= r["p95"] <= r["max"] for r in rows.values())


def test_index_statistics_count_every_choice(small_take):
    from lgi_gpu.viz.report import index_statistics

    _, index, _, result = small_take
    stats = index_statistics(index, result)
    assert stats["tet_counts"].sum() == stats["choices"] == int(result.present.sum())
    assert stats["tet_counts"].shape == (index.n_simplices,)
    assert np.isclose(stats["shape_weight"].sum(), result.present.sum())
    assert (stats["distinct_per_bundle"] <= stats["tets_per_bundle"]).all()
