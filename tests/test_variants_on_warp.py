"""The paper solve's variants (jaw bins, tag clouds, temporal smoothing) on Warp equal them on NumPy.

Every variant solves through :func:`lgi_gpu.core.pipeline.solve` and blends through
:func:`lgi_gpu.core.pipeline.blend_take` on the backend it is given, so on warp-cpu (and warp-cuda where
there is a GPU) it runs the Warp stages end to end. Tolerances, from tests/test_kernel_parity.py:

* choices (simplex, shape ids, inside flags), the jaw bins and the tag chosen per frame: identical.
  The kernels' candidates are the oracle's (the float64 test decides and weighs), so the choices are
  too (test_solve_end_to_end asserts no difference on the same kind of data).
* weights: EXACT_WEIGHT_ATOL = 1e-6 (float64 weights rounded to float32, 6e-8, plus float64
  summation order); smoothing averages them, which does not add error.
* residuals: the float32 rounding of positions (POSITION_RTOL = 2e-6 of the scale) plus what the
  weights' rounding moves a bundle point (1e-6 times the largest shape displacement).
* vertices: test_solve_end_to_end's bound, 4 float32 ulps of the largest coordinate plus 2e-6 of
  the scale, plus the weights' 1e-6 times the largest shape displacement (the jaw path re-derives
  its residual from the weights on the host). Skinning is a rotation about the hinge and the nudge
  is a minimum-norm move of a triangle's corners: neither grows an error.
"""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.core.model import Dataset
from lgi_gpu.core.pipeline import SolveParams, solve
from lgi_gpu.variants.index_set import Blender
from lgi_gpu.variants.jaw import JawRig, build_jaw_index, solve_jaw_detailed
from lgi_gpu.variants.smoothing import smooth_solve
from lgi_gpu.variants.tag_clouds import build_tag_index, solve_tags

PAPER = SolveParams(method="paper")
EXACT_WEIGHT_ATOL = 1e-6
POSITION_RTOL = 2e-6
ULP = 2.0**-24


def assert_variant_matches(what, got, want, scale):
    """``got`` (Warp) equals ``want`` (NumPy) within the module docstring's tolerances; ``scale`` is
    the largest shape displacement (dataset units)."""
    for key in ("present", "simplex", "shape_ids", "inside"):
        np.testing.assert_array_equal(getattr(got, key), getattr(want, key), err_msg=f"{what}: {key}")
    np.testing.assert_allclose(got.weights, want.weights, rtol=0, atol=EXACT_WEIGHT_ATOL,
                               err_msg=f"{what}: weights")
    np.testing.assert_allclose(got.residual, want.residual, rtol=0, atol=(POSITION_RTOL + EXACT_WEIGHT_ATOL) * scale,
                               err_msg=f"{what}: residual")
    assert got.vertices.shape == want.vertices.shape
    tol = 4 * ULP * float(np.abs(want.vertices).max()) + (2e-6 + EXACT_WEIGHT_ATOL) * scale
    np.testing.assert_allclose(got.vertices, want.vertices, rtol=0, atol=tol, err_msg=f"{what}: vertices")


def with_gaps(markers, rng, fraction=0.08):
    markers = markers.copy()
    markers[rng.random(markers.shape[:2]) < fraction] = np.nan
    return markers


@pytest.fixture(scope="module")
def jaw_case(factories):
    """A jaw set of two bins on the grid (tests/test_jaw.py's rig), and a take of jaw motion plus
    soft shapes, with noise and gaps."""
    neutral, faces, uv, face_uv = factories.grid_mesh()
    rig = JawRig([0.0, 0.0, -1.5], [1.0, 0.0, 0.0], np.clip((neutral[:, 1] - 1.0) / 2.0, 0.0, 1.0))
    soft = factories.smooth_shapes(neutral, 30, 0, amplitude=0.2)
    rng = np.random.default_rng(0)
    angles = np.where(rng.random(30) < 0.3, 0.0, rng.uniform(0.0, 0.35, 30))
    shapes = rig.skin(neutral[None] + soft, angles[:, None]) - neutral
    dataset = Dataset(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=shapes,
                      names=tuple(f"s{i:02d}" for i in range(30)), jaw=angles[:, None])
    layout = factories.grid_layout()
    index_set = build_jaw_index(dataset, layout, rig, bins=2, overlap=0.5, min_shapes=6, log=None)
    theta = 0.15 + 0.1 * np.sin(np.linspace(0.0, 3.0, 24))
    truth = rig.skin(neutral[None] + np.einsum("fs,svd->fvd", rng.uniform(0, 0.1, (24, 30)), soft), theta[:, None])
    markers = with_gaps(layout.positions(truth) + rng.normal(0, 0.01, (24, layout.n_bundles, 3)), rng)
    return index_set, markers, theta, float(np.abs(shapes).max())


@pytest.mark.parametrize("given", [True, False], ids=["jaw-given", "jaw-estimated"])
def test_jaw_solve_on_warp_equals_numpy(warp_device, jaw_case, given):
    index_set, markers, theta, scale = jaw_case
    jaw = theta if given else None
    want = solve_jaw_detailed(index_set, markers, jaw=jaw, backend="numpy")
    got = solve_jaw_detailed(index_set, markers, jaw=jaw, backend=f"warp-{warp_device}")
    np.testing.assert_array_equal(got.bins, want.bins)
    np.testing.assert_array_equal(got.jaw, want.jaw)
    assert_variant_matches("jaw", got.result, want.result, scale)
    assert np.unique(want.bins).size == 2, "the take uses both bins"  # the case covers what it claims


@pytest.mark.parametrize("recarry", [False, True])
def test_jaw_smoothing_on_warp_equals_numpy(warp_device, jaw_case, recarry):
    index_set, markers, theta, scale = jaw_case
    solved = solve_jaw_detailed(index_set, markers, jaw=theta)
    results = [smooth_solve(index_set.blender(), solved.result, markers, window=5, jaw=solved.jaw, recarry=recarry,
                            backend=backend) for backend in ("numpy", f"warp-{warp_device}")]
    want, got = results
    assert want.shape_ids.shape[2] > 4, "smoothing merged more than four shapes per bundle"  # the K-general blend
    assert_variant_matches("jaw smoothing", got, want, scale)


@pytest.fixture(scope="module")
def tag_case(factories):
    """tests/test_smoothing_rbf.py's tag clouds (happy: shapes 0-7, angry: 8-15, both: 16-23) and a
    take of ten frames from each tag's shapes, with gaps."""
    base = factories.grid_dataset(n_shapes=24, seed=5)
    happy, angry = np.zeros(24, dtype=bool), np.zeros(24, dtype=bool)
    happy[:8], angry[8:16] = True, True
    dataset = Dataset(neutral=base.neutral, faces=base.faces, uv=base.uv, face_uv=base.face_uv, shapes=base.shapes,
                      names=base.names, tags={"happy": happy, "angry": angry})
    layout = factories.grid_layout()
    rng = np.random.default_rng(1)
    frames = []
    for group in (np.arange(8), np.arange(8, 16)):
        for _ in range(10):
            a, b = rng.choice(group, 2, replace=False)
            wa, wb = rng.uniform(0.3, 0.6, 2)
            frames.append(base.neutral + wa * base.shapes[a] + wb * base.shapes[b])
    markers = with_gaps(layout.positions(np.stack(frames)), rng)
    return build_tag_index(dataset, layout, log=None), markers, float(np.abs(base.shapes).max())


@pytest.mark.parametrize("tag", [None, "happy"], ids=["chosen-by-fit", "given"])
def test_tag_solve_on_warp_equals_numpy(warp_device, tag_case, tag):
    index_set, markers, scale = tag_case
    want = solve_tags(index_set, markers, tag=tag, switch_cost=0.01, backend="numpy")
    got = solve_tags(index_set, markers, tag=tag, switch_cost=0.01, backend=f"warp-{warp_device}")
    np.testing.assert_array_equal(got.cloud, want.cloud)
    if tag is None:  # the frame costs are the fit costs of two solves: float32 rounding of positions
        assert len(set(want.tags)) == 2, "both clouds are chosen"  # the case covers what it claims
        np.testing.assert_allclose(got.costs, want.costs, rtol=0, atol=POSITION_RTOL * 10 * scale)
    assert_variant_matches("tags", got.result, want.result, scale)


@pytest.mark.parametrize("recarry", [False, True])
def test_smoothing_on_warp_equals_numpy(warp_device, small_dataset, small_layout, small_index, recarry):
    rng = np.random.default_rng(3)
    weights = 0.2 * (1.0 + np.sin(np.linspace(0, 6, 30)[:, None] + np.arange(4)))
    truth = small_dataset.neutral[None] + np.einsum("fk,kvd->fvd", weights, small_dataset.shapes[:4])
    markers = with_gaps(small_layout.positions(truth) + rng.normal(0, 0.02, (30, small_layout.n_bundles, 3)), rng)
    result = solve(small_index, markers, params=PAPER)
    blender = Blender.from_index(small_index)
    want = smooth_solve(blender, result, markers, window=5, recarry=recarry, backend="numpy")
    got = smooth_solve(blender, result, markers, window=5, recarry=recarry, backend=f"warp-{warp_device}")
    assert want.shape_ids.shape[2] > 4  # the case covers what it claims: the K-general blend
    assert_variant_matches("smoothing", got, want, float(np.abs(small_dataset.shapes).max()))
