"""Rasterised natural-neighbour weights vs the exact oracle: error and time per resolution.

Prints markdown: for random sites and for the ICT layout, per rasteriser and resolution, the max
and 95th-percentile (over rows) of the max abs weight error against the exact oracle, and the time
per call after a warm-up (median of ``--repeat``); then the per-frame re-weighting with ``--missing``
markers dropped (the session's prepare / raster / assemble split) next to the oracle.

    .venv/bin/python perf/bench_nn_raster.py                       # everything
    .venv/bin/python perf/bench_nn_raster.py --methods opencl --resolutions 256 1024
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from scipy.spatial import Delaunay

from lgi_gpu import nn_weights
from lgi_gpu.fallback import stitching as st
from lgi_gpu.model import Dataset
from lgi_gpu.nn_weights import NaturalNeighbourSession


def dense(offsets, ids, weights, n_cols):
    out = np.zeros((len(offsets) - 1, n_cols))
    np.add.at(out, (np.repeat(np.arange(len(offsets) - 1), np.diff(offsets)), ids), weights)
    return out


def errors(a, b):
    e = np.abs(a - b).max(axis=1)
    return float(e.max()), float(np.percentile(e, 95))


def timed(fn, repeat):
    fn()  # warm-up (compiles, first uploads)
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return out, float(np.median(times))


def raster_class(method):
    if method == "moderngl":
        from lgi_gpu.kernels.nn_raster_gl import GLRaster

        return GLRaster
    from lgi_gpu.kernels.nn_raster_cl import CLRaster

    return CLRaster


def random_case(n_sites=150, n_queries=9000, seed=0):
    """Random sites and queries in the unit square; candidates: nearest site and its Delaunay neighbours."""
    rng = np.random.default_rng(seed)
    sites, queries = rng.random((n_sites, 2)), rng.random((n_queries, 2))
    indptr, indices = Delaunay(sites).vertex_neighbor_vertices
    nearest = np.argmin(((queries[:, None] - sites[None]) ** 2).sum(-1), axis=1)
    rows = [np.concatenate([[o], indices[indptr[o]:indptr[o + 1]]]) for o in nearest]
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
    return sites, queries, offsets, np.concatenate(rows), (-0.05, -0.05, 1.05, 1.05)


def ict_case(missing, seed=0):
    from lgi_gpu import ict, layouts

    face = ict.load_ict_face()
    dataset = Dataset(neutral=face.neutral, faces=face.faces, uv=face.uv, face_uv=face.face_uv,
                      shapes=np.zeros((1, face.n_vertices, 3), np.float32), names=("neutral",))
    layout = layouts.default_layout(face)
    stitching = st.StitchingData.build(dataset, layout)
    present = np.ones(layout.n_bundles, dtype=bool)
    present[np.random.default_rng(seed).choice(layout.n_bundles, missing, replace=False)] = False
    return dataset, stitching, present


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["moderngl", "opencl"], choices=["moderngl", "opencl"])
    parser.add_argument("--resolutions", nargs="+", type=int, default=[256, 512, 1024, 2048])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--missing", type=int, default=10)
    parser.add_argument("--reweight-resolution", type=int, default=1024)
    args = parser.parse_args(argv)

    methods = []
    for method in args.methods:
        ok, why = nn_weights.platform_available(method)
        print(f"- {method}: {'**' + why + '**' if ok else 'unavailable: ' + why}")
        if ok:
            methods.append(method)
    print()

    print("| case | method | resolution | max error | p95 error | ms / call |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    sites, queries, offsets, cand, domain = random_case()
    exact, t_exact = timed(lambda: st.sibson_weights(sites, queries, (offsets, cand), domain=domain), 1)
    exact_w = exact[2]
    row = np.repeat(np.arange(len(queries)), np.diff(offsets))
    print(f"| random 150 sites, {len(queries)} queries | exact | - | 0 | 0 | {1e3 * t_exact:.1f} |")
    for method in methods:
        for resolution in args.resolutions:
            raster = raster_class(method)(domain, queries, resolution)
            counts, t = timed(lambda: raster.counts(sites, offsets, cand), args.repeat)
            raster.release()
            total = np.bincount(row, weights=counts, minlength=len(queries))
            w = counts / np.where(total > 0, total, 1)[row]
            e = np.zeros(len(queries))
            np.maximum.at(e, row, np.abs(w - exact_w))
            print(f"| random | {method} | {resolution} | {e.max():.4f} | {np.percentile(e, 95):.4f} | {1e3 * t:.1f} |")

    dataset, stitching, present = ict_case(args.missing)
    n_bundles = stitching.n_bundles
    exact, t_exact = timed(stitching.weights, 1)
    exact_d = dense(*exact, n_bundles)
    print(f"| ICT {n_bundles} markers, {stitching.n_vertices} vertices | exact | - | 0 | 0 | {1e3 * t_exact:.1f} |")
    for method in methods:
        for resolution in args.resolutions:
            # The box rows drop the chart from the stitching state (which otherwise supplies it).
            boxed = dataclasses.replace(stitching, uv_triangles=None)
            for state, chart, label in ((boxed, None, "box"), (stitching, dataset, "chart")):
                session = NaturalNeighbourSession(state, method=method, resolution=resolution, chart=chart)
                out, t = timed(session.weights, args.repeat)
                session.close()
                e_max, e95 = errors(dense(*out, n_bundles), exact_d)
                print(f"| ICT ({label} mask) | {method} | {resolution} | {e_max:.4f} | {e95:.4f} | {1e3 * t:.1f} |")

    print()
    print(f"Per-frame re-weighting, ICT, {args.missing} markers missing, resolution {args.reweight_resolution}"
          " (chart mask), median of repeats:")
    print()
    print("| method | total ms | prepare ms (Voronoi over present, candidates) | raster ms | assemble ms | "
          "max / p95 error vs exact |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    exact_m, t_exact_m = timed(lambda: stitching.weights(present), args.repeat)
    exact_md = dense(*exact_m, n_bundles)
    print(f"| exact | {1e3 * t_exact_m:.1f} | - | - | - | 0 |")
    for method in methods:
        session = NaturalNeighbourSession(stitching, method=method, resolution=args.reweight_resolution, chart=dataset)
        session.weights(present)
        splits = []
        for _ in range(args.repeat):
            out = session.weights(present)
            splits.append([session.timings[k] for k in ("total", "prepare", "raster", "assemble")])
        session.close()
        total, prepare, raster, assemble = np.median(np.array(splits), axis=0) * 1e3
        e_max, e95 = errors(dense(*out, n_bundles), exact_md)
        print(f"| {method} | {total:.1f} | {prepare:.1f} | {raster:.1f} | {assemble:.1f} | {e_max:.3f} / {e95:.3f} |")


if __name__ == "__main__":
    main()
