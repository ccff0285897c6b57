"""Bad datasets and layouts get a ValueError that names the input."""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.core.model import BundleLayout, Dataset


def _parts(factories):
    neutral, faces, uv, face_uv = factories.grid_mesh(5)
    shapes = factories.smooth_shapes(neutral, 3, 0)
    return dict(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=shapes, names=("a", "b", "c"))


@pytest.mark.parametrize("change, message", [
    (lambda p: p.update(faces=p["faces"] + 100), "faces holds indices"),
    (lambda p: p.update(faces=p["faces"] - 5), "faces holds indices"),
    (lambda p: p.update(face_uv=p["face_uv"] + 1000), "face_uv holds indices"),
    (lambda p: p.update(shapes=p["shapes"][:, :-1]), "shapes have 24 vertices but neutral has 25"),
    (lambda p: p.update(shapes=p["shapes"][:0], names=()), "shapes is empty"),
    (lambda p: p["shapes"].__setitem__((0, 0, 0), np.nan), "shapes holds 1 NaN"),
    (lambda p: p["neutral"].__setitem__((0, 0), np.inf), "neutral holds 1 NaN or infinite"),
    (lambda p: p.update(names=("a", "a", "c")), "unique"),
    (lambda p: p.update(names=("a",)), "names has 1 entries for 3 shapes"),
    (lambda p: p.update(faces=p["faces"].astype(float) + 0.5), "integer indices"),
])
def test_bad_dataset(factories, change, message):
    parts = _parts(factories)
    change(parts)
    with pytest.raises(ValueError, match=message):
        Dataset(**parts)


def test_layout_checks(factories):
    dataset = Dataset(**_parts(factories))
    with pytest.raises(ValueError, match="unique"):
        BundleLayout.from_vertices(["x", "x"], [1, 2])
    with pytest.raises(ValueError, match="empty"):
        BundleLayout((), np.zeros((0, 3), int), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="sum to 1"):
        BundleLayout(("x",), np.array([[0, 1, 2]]), np.array([[0.5, 0.1, 0.1]]))
    with pytest.raises(ValueError, match="refers to vertex 99"):
        BundleLayout.from_vertices(["x"], [99]).check_against(dataset)
    with pytest.raises(ValueError, match="share mesh vertex"):
        BundleLayout(("x", "y"), np.array([[0, 1, 2], [2, 3, 4]]), np.full((2, 3), 1 / 3)).check_against(dataset)
    region = Dataset(**_parts(factories), marker_region=10)
    with pytest.raises(ValueError, match="outside the dataset's marker region"):
        BundleLayout.from_vertices(["x"], [20]).check_against(region)
