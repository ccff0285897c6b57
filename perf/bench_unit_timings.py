"""Timings that used to be wall-clock asserts in the unit tests, printed instead of asserted.

Speed belongs here, not in tests/: a loaded machine made the asserts fail while the code was right.
Each row is the median of ``--repeat`` runs (after one warm-up where noted) of what the test of the same
name exercises; the "was asserted" column is the limit the test used to enforce.

    python perf/bench_unit_timings.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def _median_seconds(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _farthest_points(points, count):
    chosen = [0]
    gap = np.linalg.norm(points - points[0], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(gap)))
        gap = np.minimum(gap, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)

    from lgi_gpu.core.model import BundleLayout, Dataset
    from lgi_gpu.datasets.ict import ActorFace, default_dataset, load_embedded_take, load_ict_face
    from lgi_gpu.fallback import stitching as st

    rows = []
    actor = ActorFace()
    take = load_embedded_take("S07-001").weights[:1000]
    rows.append(("tests/test_ict.py", "ActorFace.displacements, 1000 frames, chunk 128",
                 _median_seconds(lambda: actor.displacements(take, chunk=128), args.repeat), 10.0))
    rows.append(("tests/test_ict.py", "default_dataset() (300 ROM poses + singles)",
                 _median_seconds(default_dataset, args.repeat), 15.0))

    face = load_ict_face()
    dataset = Dataset(face.neutral, face.faces, face.uv, face.face_uv, np.zeros((1,) + face.neutral.shape),
                      ("dummy",), marker_region=int(face.narrow_face_vertex_count))
    layout = BundleLayout.from_vertices([f"b{k}" for k in range(150)],
                                        _farthest_points(face.neutral[:6706].astype(np.float64), 150))

    def full():
        st.StitchingData.build(dataset, layout).weights()

    rows.append(("tests/test_stitching.py", "ICT stitching: build + full weights, 150 bundles",
                 _median_seconds(full, args.repeat), 2.0))
    stitching = st.StitchingData.build(dataset, layout)
    stitching.weights()
    present = np.ones(layout.n_bundles, dtype=bool)
    present[np.random.default_rng(3).choice(layout.n_bundles, 10, replace=False)] = False

    rows.append(("tests/test_stitching.py", "ICT stitching: re-weighting, 10 bundles missing",
                 _median_seconds(lambda: stitching.weights(present), args.repeat), 1.0))

    width = max(len(r[1]) for r in rows)
    print(f"{'test file':<26}{'what':<{width + 2}}{'median s':>10}{'was asserted':>14}")
    for where, what, seconds, limit in rows:
        print(f"{where:<26}{what:<{width + 2}}{seconds:>10.3f}{'< ' + format(limit, 'g') + ' s':>14}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
