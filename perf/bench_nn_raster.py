"""Rasterised natural-neighbour weights vs the exact oracle: error and time per resolution.

Prints markdown: for random sites and for the ICT layout, per rasteriser and resolution, the max
and 95th-percentile (over rows) of the max abs weight error against the exact oracle, and the time
per call after a warm-up (median of ``--repeat``; the ICT rows time the full rebuild); then the
per-frame re-weighting with each of ``--missing`` markers dropped (``--sets`` random sets each):
the session's prepare / raster / assemble split, medians over sets and repeats, for the
incremental path (what a session does per frame) and the full rebuild, next to the oracle.

    .venv/bin/python perf/bench_nn_raster.py                       # everything
    .venv/bin/python perf/bench_nn_raster.py --methods opencl --resolutions 256 1024
    .venv/bin/python perf/bench_nn_raster.py --methods opencl --only-reweight --missing 1 5 10
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import Delaunay

from lgi_gpu.core.model import Dataset
from lgi_gpu.fallback import stitching as st
from lgi_gpu.stitching import nn_weights
from lgi_gpu.stitching.nn_weights import NaturalNeighbourSession


def dense(offsets, ids, weights, n_cols):
    """CSR weights (repeated ids summed) as a dense (rows, n_cols) array."""
    return sp.csr_matrix((weights, ids, offsets), shape=(len(offsets) - 1, n_cols)).toarray()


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


@functools.lru_cache(maxsize=1)
def ict_stitching():
    from lgi_gpu.datasets import ict, layouts

    face = ict.load_ict_face()
    dataset = Dataset(neutral=face.neutral, faces=face.faces, uv=face.uv, face_uv=face.face_uv,
                      shapes=np.zeros((1, face.n_vertices, 3), np.float32), names=("neutral",))
    return dataset, st.StitchingData.build(dataset, layouts.default_layout(face))


def ict_case(missing, seed=0):
    """The ICT face's dataset, stitching state (built once) and a present mask with ``missing`` random bundles off."""
    dataset, stitching = ict_stitching()
    present = np.ones(stitching.n_bundles, dtype=bool)
    present[np.random.default_rng(seed).choice(stitching.n_bundles, missing, replace=False)] = False
    return dataset, stitching, present


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["moderngl", "opencl"], choices=["moderngl", "opencl"])
    parser.add_argument("--resolutions", nargs="+", type=int, default=[256, 512, 1024, 2048])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--missing", nargs="+", type=int, default=[1, 5, 10],
                        help="markers dropped per re-weighting frame (one table row each)")
    parser.add_argument("--sets", type=int, default=2, help="random missing sets per --missing count")
    parser.add_argument("--reweight-resolution", type=int, default=1024)
    parser.add_argument("--only-reweight", action="store_true", help="skip the error / resolution tables")
    args = parser.parse_args(argv)

    methods = []
    for method in args.methods:
        ok, why = nn_weights.platform_available(method)
        print(f"- {method}: {'**' + why + '**' if ok else 'unavailable: ' + why}")
        if ok:
            methods.append(method)
    print()

    if not args.only_reweight:
        accuracy_tables(methods, args)
    reweight_table(methods, args)


def accuracy_tables(methods, args):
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

    dataset, stitching, _ = ict_case(0)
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
                # The full rebuild: with every marker present the session would return its kept solution.
                out, t = timed(lambda: session.weights(incremental=False), args.repeat)
                session.close()
                e_max, e95 = errors(dense(*out, n_bundles), exact_d)
                print(f"| ICT ({label} mask) | {method} | {resolution} | {e_max:.4f} | {e95:.4f} | {1e3 * t:.1f} |")
    print()


def reweight_table(methods, args):
    dataset, stitching, _ = ict_case(0)
    n_bundles = stitching.n_bundles
    # The references (oracle, full rebuild) get fewer repeats: a slow platform keeps the run short.
    ref_repeat = min(args.repeat, 3)
    print(f"Per-frame re-weighting, ICT ({n_bundles} markers, {stitching.n_vertices} vertices), resolution "
          f"{args.reweight_resolution} (chart mask), {args.sets} random missing sets x {args.repeat} repeats "
          f"({ref_repeat} for the oracle and the full rebuild), medians; rebuilt = query rows / vertex rows "
          "recomputed:")
    print()
    print("| method | path | missing | total ms | prepare ms | raster ms | assemble ms | prepare + assemble ms | "
          "rebuilt | max / p95 error vs exact |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    cases = {m: [ict_case(m, seed=s)[2] for s in range(args.sets)] for m in args.missing}
    for missing, sets in cases.items():
        times = []
        for present in sets:
            _, t = timed(lambda present=present: stitching.weights(present), ref_repeat)
            times.append(t)
        print(f"| exact | incremental oracle | {missing} | {1e3 * np.median(times):.1f} | - | - | - | - | - | 0 |")
    for method in methods:
        session = NaturalNeighbourSession(stitching, method=method, resolution=args.reweight_resolution, chart=dataset)
        session.weights()  # warm-up: compiles, keeps the all-present solution
        for missing, sets in cases.items():
            for label, incremental in (("incremental", True), ("full rebuild", False)):
                splits, rebuilt, errs = [], [], []
                for present in sets:
                    out = session.weights(present, incremental=incremental)  # warm-up (buffer sizes)
                    for _ in range(args.repeat if incremental else ref_repeat):
                        out = session.weights(present, incremental=incremental)
                        splits.append([session.timings[k] for k in ("total", "prepare", "raster", "assemble")])
                    rebuilt.append([session.rebuilt["queries"], session.rebuilt["vertices"]])
                    errs.append(errors(dense(*out, n_bundles), dense(*stitching.weights(present), n_bundles)))
                splits = np.array(splits) * 1e3
                total, prepare, raster, assemble = np.median(splits, axis=0)
                cpu = np.median(splits[:, 1] + splits[:, 3])
                queries, vertices = np.median(np.array(rebuilt), axis=0)
                e_max, e95 = np.max([e[0] for e in errs]), np.max([e[1] for e in errs])
                print(f"| {method} | {label} | {missing} | {total:.2f} | {prepare:.2f} | {raster:.2f} | "
                      f"{assemble:.2f} | {cpu:.2f} | {queries:.0f} / {vertices:.0f} | {e_max:.3f} / {e95:.3f} |")
        session.close()


if __name__ == "__main__":
    main()
