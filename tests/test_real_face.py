"""The method on the real ICT face: verification and a held-out take from noisy markers.

A reduced range-of-motion dataset (60 sampled poses + single shapes + in-betweens) keeps this
fast; the full default dataset is exercised by `lgi demo` and perf/heldout_benchmark.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.core import pipeline
from lgi_gpu.datasets import ict, layouts
from lgi_gpu.evaluation.verify import verify_index
from lgi_gpu.io.markers import corrupt_markers

PAPER = pipeline.SolveParams(method="paper")  # the paper's solve, whose internals these tests check

MM = 0.1  # the ICT face is in centimetres


@pytest.fixture(scope="module")
def face_index():
    dataset = ict.make_rom_dataset(ict.load_embedded_take("alex_rom_3").weights, n_poses=60)
    layout = layouts.default_layout(dataset)
    return dataset, layout, pipeline.build_index(dataset, layout, log=None)


def test_verification_on_the_ict_face(face_index):
    """Issue target: max vertex error <= 0.01 mm over the narrow face, except shapes that another
    shape matches at every bundle (listed by the report, none expected to fail)."""
    _, _, index = face_index
    report = verify_index(index, threshold=0.01 * MM)
    assert len(report.failures) == 0, "\n".join(report.lines(MM))
    assert report.max_bundle_residual < 1e-4 * MM


def test_held_out_take_passes_through_every_present_marker(face_index):
    dataset, layout, index = face_index
    take = ict.load_embedded_take("S07-001").weights[::40][:40]
    truth = dataset.neutral[None].astype(np.float64) + ict.ActorFace().displacements(take)
    markers = corrupt_markers(layout.positions(truth), missing_fraction=0.05, seed=1)
    result = pipeline.solve(index, markers, params=PAPER)
    present = ~np.isnan(markers).any(axis=2)
    assert np.isfinite(result.vertices).all()
    assert (~result.inside[present]).any(), "expected some markers outside every tet on a held-out take"
    on_surface = layout.positions(result.vertices)
    residual = np.linalg.norm(on_surface - markers, axis=2)[present]
    assert residual.max() <= 1e-4 * MM  # issue target, projected bundles included
    error = np.linalg.norm(result.vertices - truth, axis=2)[:, : dataset.marker_region]
    assert error.mean() < 2.0 * MM  # a sanity bound: the benchmark reports the real numbers


def test_filter_stage_on_warp_on_the_ict_face(face_index, warp_device, check_filter_stage):
    """The filter stage's kernels on the ICT face: a held-out take's noisy markers with gaps, in the
    default fit's shape modes (the 450 coordinates of 150 markers), against the oracle."""
    dataset, layout, index = face_index
    take = ict.load_embedded_take("S07-001").weights[:60]
    truth = dataset.neutral[None].astype(np.float64) + ict.ActorFace().displacements(take)
    markers = corrupt_markers(layout.positions(truth), seed=2)
    variance = np.tile((np.array([0.5, 0.5, 1.0]) * MM) ** 2, (index.n_bundles, 1))
    check_filter_stage(markers, variance, warp_device, pipeline.fit_model(index, 2).gram)


def test_tiled_blend_on_the_ict_face(face_index, warp_device, check_tiled_blend):
    """The default fit's blend kernels on the ICT face (9,409 vertices, ~4 stitching entries each)."""
    check_tiled_blend(face_index[2], warp_device)


def test_local_inverse_kernel_on_the_ict_face(face_index, warp_device, check_local_inverses):
    """The default fit's local blocks of the ICT face (150 neighbourhoods of 90-198 rows), inverted by
    the kernel, at the noise the README's benchmark gives (0.5 mm across, 1 mm in depth)."""
    index = face_index[2]
    variance = np.tile((np.array([0.5, 0.5, 1.0]) * MM) ** 2, (index.n_bundles, 1))
    check_local_inverses(pipeline.fit_model(index, 2), variance, warp_device, local_prior=0.01)
