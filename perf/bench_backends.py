"""Frames per second of every solve backend, stage by stage, on the ICT face.

Usage::

    python perf/bench_backends.py                       # all backends here, ICT face, 200 shapes
    python perf/bench_backends.py --meshes base,sub2 --shapes 200,1000 --frames 1000
    python perf/bench_backends.py --backends warp-cuda --meshes base,sub2 --shapes 200,1000,5000

Datasets: the ICT face (9409 vertices) and the ICT face subdivided twice (midpoint subdivision
of its quads, UVs and shapes interpolated linearly: ~150k vertices), with 200, 1000 or 5000
shapes (the actor's range of motion: farthest-point samples of the embedded takes evaluated
through ``ict.ActorFace``, plus its 108 single-expression shapes) and the 150-marker default
layout. The take is ``alex_rom_4`` (held out from the shapes), ``--frames`` long (looped).

Stages timed (each after a warm-up call on a few frames, so Warp's compile is not counted):

* containment: span projection, grid lookup + containment, hull projection of the outside pairs
* choice: reproduced points, neighbour-fit costs, the choice along time
* batch (Warp): the whole take end to end through ``pipeline.solve`` on ``WarpStages``, the paper's
  solve (:mod:`lgi_gpu.kernels.batch`) and the default one (the neighbourhood fit, with the
  README's 0.5 / 1 mm noise given; each repeat a new take): markers up once, every stage and the blend on the device,
  the results and float32 vertices down once (best of 3)
* blend: the dense natural-neighbour blend; for Warp also the kernel alone on device-resident
  inputs (no upload, no download), beside the memory-bandwidth floor: the bytes that must move
  (float32 output written once, each distinct (shape, vertex) row a vertex needs read once per
  frame) over the device's measured copy bandwidth.

The NumPy backend (the float64 oracle, vectorised NumPy/SciPy) is the baseline; it is timed on
``--baseline-frames`` frames spread evenly over the take, its rate per frame. Indexes are cached
in ``--cache-dir``; a missing one is built on ``--build-workers`` processes (default: every core)
and the table is followed by what building took. Configurations that would not fit this machine's
memory are skipped, saying so.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from lgi_gpu.core import build_workers, pipeline
from lgi_gpu.core.backends import get_backend, warp_available
from lgi_gpu.core.index import IndexFileError, load_index, save_index
from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.datasets import ict, layouts
from lgi_gpu.fallback import solve as oracle

N_SINGLE_SHAPES = 108  # the actor's single expressions at 1 and 0.5, and two jaw in-betweens


# ------------------------------------------------------------------------------------------
# Datasets
# ------------------------------------------------------------------------------------------

def subdivide_quads(faces: np.ndarray, n_points: int):
    """Midpoint subdivision of a quad mesh: each quad becomes four.

    Parameters
    ----------
    faces : (F, 4) int array
    n_points : int

    Returns
    -------
    faces : (4F, 4) int64
    interpolation : (n_points + E + F, n_points) sparse matrix
        New points from old ones: the old points, then edge midpoints, then face centres.
    """
    faces = np.asarray(faces, dtype=np.int64)
    n_faces = faces.shape[0]
    edges = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    edge_id = n_points + inverse.reshape(n_faces, 4)  # edge k of a face joins corners k, k+1
    centre = n_points + unique.shape[0] + np.arange(n_faces)
    a, b, c, d = faces.T
    ab, bc, cd, da = edge_id.T
    new_faces = np.concatenate([np.stack([a, ab, centre, da], 1), np.stack([ab, b, bc, centre], 1),
                                np.stack([centre, bc, c, cd], 1), np.stack([da, centre, cd, d], 1)])
    rows = np.concatenate([np.arange(n_points), np.repeat(n_points + np.arange(unique.shape[0]), 2),
                           np.repeat(centre, 4)])
    cols = np.concatenate([np.arange(n_points), unique.ravel(), faces.ravel()])
    vals = np.concatenate([np.ones(n_points), np.full(2 * unique.shape[0], 0.5), np.full(4 * n_faces, 0.25)])
    n_new = n_points + unique.shape[0] + n_faces
    return new_faces, sp.csr_matrix((vals, (rows, cols)), shape=(n_new, n_points))


def subdivided(dataset: Dataset, times: int) -> Dataset:
    """``dataset`` with its quads subdivided ``times`` times; old vertices keep their ids (so a
    layout on the original stays valid and the marker region is unchanged)."""
    neutral, faces, uv, face_uv = dataset.neutral, dataset.faces, dataset.uv, dataset.face_uv
    shapes = dataset.shapes
    for _ in range(times):
        new_faces, interp = subdivide_quads(faces, neutral.shape[0])
        new_face_uv, interp_uv = subdivide_quads(face_uv, uv.shape[0])
        neutral = (interp @ neutral.astype(np.float64)).astype(np.float32)
        uv = interp_uv @ uv.astype(np.float64)
        flat = shapes.transpose(1, 0, 2).reshape(shapes.shape[1], -1)  # (V, S * 3)
        shapes = (interp @ flat).astype(np.float32).reshape(-1, shapes.shape[0], 3).transpose(1, 0, 2)
        faces, face_uv = new_faces, new_face_uv
    return Dataset(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=np.ascontiguousarray(shapes),
                   names=dataset.names, jaw=dataset.jaw, marker_region=dataset.marker_region)


def rom_dataset(n_shapes: int, actor: ict.ActorFace) -> Dataset:
    """The actor's range of motion with about ``n_shapes`` shapes (duplicates are dropped)."""
    pool = [ict.load_embedded_take(name).weights for name in ("alex_rom_3", "S07-001")]
    pool = np.concatenate(pool)
    if n_shapes - N_SINGLE_SHAPES > pool.shape[0] // 2:
        # More poses than the takes offer distinct ones: add blends of two random take frames.
        rng = np.random.default_rng(0)
        i, j = rng.integers(0, pool.shape[0], (2, 4 * n_shapes))
        t = rng.random((4 * n_shapes, 1))
        pool = np.concatenate([pool, (1 - t) * pool[i] + t * pool[j]])
    return ict.make_rom_dataset(pool, n_poses=max(0, n_shapes - N_SINGLE_SHAPES), seed=0, actor=actor)


def mesh_dataset(mesh: str, n_shapes: int, actor) -> tuple[Dataset, BundleLayout]:
    base = rom_dataset(n_shapes, actor)
    layout = layouts.default_layout(base)
    if mesh == "base":
        return base, layout
    return subdivided(base, int(mesh.removeprefix("sub"))), layout


def cached_index(mesh: str, n_shapes: int, actor, cache_dir: Path, log, workers: int = 0):
    """The index of ``mesh_dataset(mesh, n_shapes)``, loaded from ``cache_dir`` or built on
    ``workers`` processes (0: every core) and saved there.

    Returns
    -------
    index : LgiIndex
    build : str or None
        One line of what building took (None when the cache had it).
    """
    path = cache_dir / f"ict_{mesh}_{n_shapes}.npz"
    try:
        return load_index(path), None
    except IndexFileError:
        pass
    start = time.perf_counter()
    dataset, layout = mesh_dataset(mesh, n_shapes, actor)
    t_dataset = time.perf_counter() - start
    workers = min(workers or build_workers.default_build_workers(), layout.n_bundles)  # what the build will use
    index, t_build = timed(lambda: pipeline.build_index(dataset, layout, log=None, workers=workers))
    _, t_save = timed(save_index, index, path)
    build = (f"{path.name}: {index.n_vertices} vertices, {index.n_shapes - 1} shapes, {index.n_simplices:,} "
             f"simplices; dataset {t_dataset:.1f} s, build {t_build:.1f} s on {workers} worker"
             f"{'s' if workers > 1 else ''}, save {t_save:.1f} s")
    log("built " + build)
    return index, build


def take_markers(index, actor, n_frames: int) -> np.ndarray:
    """(F, J, 3): the held-out take alex_rom_4 through the actor, looped to ``n_frames``."""
    weights = ict.load_embedded_take("alex_rom_4").weights
    weights = weights[np.arange(n_frames) % weights.shape[0]]
    layout = BundleLayout(tuple(index.bundle_names), index.bundle_triangles, index.bundle_barycentric)
    # Bundles sit on original vertices, which subdivision keeps: evaluate on the actor's mesh.
    out = np.empty((n_frames, index.n_bundles, 3))
    for start in range(0, n_frames, 256):
        sl = slice(start, min(start + 256, n_frames))
        out[sl] = layout.positions(actor.neutral[None] + actor.displacements(weights[sl]))
    return out


# ------------------------------------------------------------------------------------------
# Stages, as pipeline.solve wires them
# ------------------------------------------------------------------------------------------

def run_containment(stages, index, markers):
    present = ~np.isnan(markers).any(axis=2)
    pair_frame, pair_bundle = np.nonzero(present)
    pair_markers = markers[pair_frame, pair_bundle]
    pair, simplex, weights, outside = pipeline.candidate_simplices(stages, index, pair_markers, pair_bundle)
    return dict(present=present, pair_frame=pair_frame, pair_bundle=pair_bundle, pair_markers=pair_markers,
                pair=pair, simplex=simplex, weights=weights, n_outside=int(outside.size))


def run_choice(stages, index, markers, c, temporal_weight=0.01):
    reproduced = stages.reproduced_points(c["simplex"], c["weights"], index, c["pair_bundle"][c["pair"]])
    own = np.linalg.norm(c["pair_markers"][c["pair"]] - reproduced, axis=1)
    fit = stages.neighbour_fit_costs(c["pair"], c["simplex"], c["weights"], c["pair_frame"], c["pair_bundle"],
                                     markers, c["present"], index)
    chosen = stages.choose_over_time(c["pair"], c["simplex"], fit + own, c["pair_frame"], c["pair_bundle"],
                                     markers.shape[0], index.n_bundles, index, temporal_weight)
    n_frames, n_bundles = markers.shape[:2]
    shape_ids = np.zeros((n_frames, n_bundles, 4), dtype=np.int64)
    weights = np.zeros((n_frames, n_bundles, 4))
    residual = np.zeros((n_frames, n_bundles, 3))
    shape_ids[c["pair_frame"], c["pair_bundle"]] = index.simplex_shapes[c["simplex"][chosen]]
    weights[c["pair_frame"], c["pair_bundle"]] = c["weights"][chosen]
    residual[c["pair_frame"], c["pair_bundle"]] = c["pair_markers"] - reproduced[chosen]
    return shape_ids, weights, residual


def timed(fn, *args):
    start = time.perf_counter()
    result = fn(*args)
    return result, time.perf_counter() - start


def copy_bandwidth(backend: str) -> float:
    """Measured copy bandwidth of the backend's memory, bytes/s (read + write counted)."""
    n = 1 << 28  # 256 MiB
    if backend == "numpy" or backend == "warp-cpu":
        a = np.ones(n, dtype=np.uint8)
        b = np.empty_like(a)
        np.copyto(b, a)
        best = min(timed(np.copyto, b, a)[1] for _ in range(3))
        return 2 * n / best
    import warp as wp

    a = wp.ones(n // 4, dtype=wp.float32, device="cuda")
    b = wp.empty_like(a)
    wp.copy(b, a)
    wp.synchronize_device("cuda")
    times = []
    for _ in range(5):
        start = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device("cuda")
        times.append(time.perf_counter() - start)
    return 2 * n / min(times)


def blend_floor_bytes(index, shape_ids, offsets, bundles, sample: int = 16) -> float:
    """Bytes per frame the blend must move: float32 output, plus each distinct (shape, vertex)
    row a vertex needs, read once (estimated on ``sample`` frames)."""
    vertex = np.repeat(np.arange(index.n_vertices), np.diff(offsets))
    distinct = []
    for f in np.linspace(0, shape_ids.shape[0] - 1, min(sample, shape_ids.shape[0])).astype(int):
        ids = shape_ids[f][bundles]  # (W, 4)
        key = np.unique(vertex[:, None].astype(np.int64) * index.n_shapes + ids)
        distinct.append(key.size)
    return 12.0 * index.n_vertices + 12.0 * float(np.mean(distinct))


def warp_blend_kernel_seconds(stages, index, shape_ids, weights, residual, offsets, bundles, stitch_weights) -> float:
    """The blend kernel alone on device-resident inputs (best of 3 launches, synchronised)."""
    import warp as wp

    from lgi_gpu.kernels import blend

    dindex = stages.device_index(index)
    neutral, shapes = dindex.mesh()
    dev = dindex.device
    chunk = max(1, (1 << 30) // (12 * index.n_vertices))
    frames = min(chunk, shape_ids.shape[0])
    up = lambda a, t: wp.array(a, dtype=t, device=dev)  # noqa: E731
    args = [up(shape_ids[:frames].astype(np.int32), wp.vec4i), up(weights[:frames].astype(np.float32), wp.vec4f),
            up(residual[:frames].astype(np.float32), wp.vec3f), up(offsets.astype(np.int32), wp.int32),
            up(bundles.astype(np.int32), wp.int32), up(stitch_weights.astype(np.float32), wp.float32)]
    out = wp.empty((frames, index.n_vertices), dtype=wp.vec3f, device=dev)
    blend.blend_vertices(neutral, shapes, *args, out=out)
    wp.synchronize_device(dev)
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        blend.blend_vertices(neutral, shapes, *args, out=out)
        wp.synchronize_device(dev)
        best = min(best, time.perf_counter() - start)
    return best / frames  # seconds per frame


PAPER = pipeline.SolveParams(method="paper")
DEFAULT_FIT = pipeline.SolveParams(noise_mm=(0.5, 1.0))   # the default solve, the README's noise given


def warp_batch_seconds(stages, index, markers, repeat: int = 3, params=PAPER) -> float:
    """The whole take through ``pipeline.solve`` on the Warp stages: upload, every stage, the blend,
    the float32 download (best of ``repeat``, after a warm-up on a few frames). Each repeat is a
    new take: what a solve of the take cached (the fit's inverses, re-weightings) is forgotten."""
    pipeline.solve(index, markers[:4], backend=stages, params=params)
    best = np.inf
    for _ in range(repeat):
        pipeline.clear_fit_cache()
        pipeline.clear_weight_cache()
        _, seconds = timed(lambda: pipeline.solve(index, markers, backend=stages, params=params))
        best = min(best, seconds)
    return best


# ------------------------------------------------------------------------------------------
# Memory
# ------------------------------------------------------------------------------------------

def host_index_bytes(index) -> int:
    return int(sum(v.nbytes for v in vars(index).values() if isinstance(v, np.ndarray)))


def available_host_bytes() -> int:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


def estimated_host_bytes(n_vertices: int, n_shapes: int, n_frames: int, backends) -> int:
    """Peak host bytes of one configuration: the shapes (dataset, index, a Warp-CPU device copy
    and build temporaries) and the blend's float64 output with its float32 download."""
    shapes = (n_shapes + 1) * n_vertices * 12
    copies = 3 + ("warp-cpu" in backends)
    return copies * shapes + n_frames * n_vertices * (24 + 12)


def fmt_rate(frames: int, seconds: float) -> str:
    return "-" if not np.isfinite(seconds) or seconds <= 0 else f"{frames / seconds:,.0f}"


def fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return ""


# ------------------------------------------------------------------------------------------
# Main
# ------------------------------------------------------------------------------------------

def bench_one(backend_name, index, markers, baseline_frames, log):
    solve_stages = get_backend(backend_name)
    # Each stage alone, host arrays in and out: the oracle's functions, or the kernels behind them.
    if backend_name == "numpy":
        stages = oracle
    else:
        from lgi_gpu.kernels.stages import make_backend  # Warp only where it is asked for

        stages = make_backend(backend_name.split("-", 1)[1])
    frames = markers.shape[0] if backend_name != "numpy" else min(baseline_frames, markers.shape[0])
    # The baseline gets frames spread evenly over the take (outside pairs included in proportion).
    m = markers[np.linspace(0, markers.shape[0] - 1, frames).astype(int)] if frames < markers.shape[0] else markers
    # Warm-up: compile kernels, upload the index (the upload is per index, once).
    warm = run_containment(solve_stages, index, m[:4])
    sid, w, r = run_choice(stages, index, m[:4], warm)
    offsets, bundles, stitch_weights = index.stitching().weights(np.ones(index.n_bundles, dtype=bool))
    stages.blend_vertices(index, sid[:2], w[:2], r[:2], offsets, bundles, stitch_weights)

    c, t_contain = timed(run_containment, solve_stages, index, m)
    (shape_ids, weights, residual), t_choice = timed(run_choice, stages, index, m, c)
    blend_frames = frames
    _, t_blend = timed(stages.blend_vertices, index, shape_ids, weights, residual, offsets, bundles, stitch_weights)
    row = dict(backend=backend_name, frames=frames, contain=fmt_rate(frames, t_contain),
               choice=fmt_rate(frames, t_choice), blend=fmt_rate(blend_frames, t_blend),
               candidates=c["simplex"].size, outside=c["n_outside"])
    if backend_name.startswith("warp"):
        t_batch = warp_batch_seconds(solve_stages, index, m)
        row["batch"] = fmt_rate(frames, t_batch)
        row["fit_batch"] = fmt_rate(frames, warp_batch_seconds(solve_stages, index, m, params=DEFAULT_FIT))
        row["staged_sum"] = fmt_rate(frames, t_contain + t_choice + t_blend)
        per_frame = warp_blend_kernel_seconds(stages, index, shape_ids, weights, residual, offsets, bundles,
                                              stitch_weights)
        row["kernel"] = f"{1.0 / per_frame:,.0f}"
        dindex = stages.device_index(index)
        n_pairs = c["pair_frame"].size
        solve_bytes = (c["simplex"].size * (4 + 16 + 4 + 4) + n_pairs * (12 * 3 + 4 * 4)
                       + markers.shape[0] * index.n_bundles * (12 + 4 + 4)
                       + min(frames, max(1, (1 << 30) // (12 * index.n_vertices))) * index.n_vertices * 12)
        row["device_index"] = fmt_bytes(dindex.nbytes())
        row["solve_mem"] = fmt_bytes(solve_bytes)
    else:
        row["batch"] = "-"
        row["fit_batch"] = "-"
        row["kernel"] = "-"
        row["device_index"] = "-"
        row["solve_mem"] = fmt_bytes(c["simplex"].size * (8 + 32 + 8 + 8) + frames * index.n_vertices * 24)
    floor_bytes = blend_floor_bytes(index, shape_ids, offsets, bundles)
    bandwidth = copy_bandwidth(backend_name)
    row["floor"] = f"{bandwidth / floor_bytes:,.0f}"
    row["bandwidth"] = f"{bandwidth / 1e9:.1f} GB/s"
    log(f"  {backend_name}: {row}")
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backends", default="numpy,warp-cpu,warp-cuda",
                        help="comma-separated; those not available here are skipped")
    parser.add_argument("--meshes", default="base", help="base (ICT face) and/or sub2 (subdivided twice)")
    parser.add_argument("--shapes", default="200", help="comma-separated dataset sizes, e.g. 200,1000,5000")
    parser.add_argument("--frames", type=int, default=1000, help="take length")
    parser.add_argument("--baseline-frames", type=int, default=100,
                        help="frames the NumPy baseline is timed on (its rate is per frame)")
    parser.add_argument("--cache-dir", default=os.environ.get("LGI_BENCH_CACHE", "/tmp/lgi_bench"))
    parser.add_argument("--build-workers", type=int, default=0,
                        help="processes building an index missing from the cache (0: every core)")
    parser.add_argument("--memory-fraction", type=float, default=0.8,
                        help="skip configurations estimated above this fraction of available memory")
    args = parser.parse_args(argv)

    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    try:  # keep Warp's init lines out of the table on stdout
        from lgi_gpu.kernels.stages import quiet_warp

        quiet_warp()
    except ImportError:
        pass
    cache_dir = Path(args.cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    backends = []
    for name in args.backends.split(","):
        if name != "numpy" and not warp_available(name.split("-", 1)[1]):
            log(f"skipping {name}: Warp found no {name.split('-', 1)[1]} device here")
            continue
        backends.append(name)
    actor = ict.ActorFace()
    rows, skipped, builds = [], [], []
    for mesh in args.meshes.split(","):
        vertices = {"base": ict.load_ict_face().n_vertices}.get(mesh)
        for n_shapes in [int(s) for s in args.shapes.split(",")]:
            n_vertices = vertices or 9409 * 4 ** int(mesh.removeprefix("sub") or 0)  # for the memory check
            need = estimated_host_bytes(n_vertices, n_shapes, args.frames, backends)
            have = args.memory_fraction * available_host_bytes()
            if need > have:
                skipped.append(f"{mesh} x {n_shapes} shapes: needs ~{fmt_bytes(need)} of host memory, "
                               f"{fmt_bytes(have)} usable here")
                log("skipping", skipped[-1])
                continue
            log(f"{mesh}, {n_shapes} shapes:")
            index, build = cached_index(mesh, n_shapes, actor, cache_dir, log, workers=args.build_workers)
            if build:
                builds.append(build)
            markers = take_markers(index, actor, args.frames)
            for backend in backends:
                if backend == "warp-cuda":
                    import warp as wp

                    need_dev = (index.n_shapes * index.n_vertices * 12 + host_index_bytes(index) // 2
                                + (1 << 30))
                    if need_dev > wp.get_device("cuda").total_memory:
                        skipped.append(f"{mesh} x {n_shapes} on warp-cuda: needs ~{fmt_bytes(need_dev)} of GPU memory")
                        log("skipping", skipped[-1])
                        continue
                row = bench_one(backend, index, markers, args.baseline_frames, log)
                row.update(mesh=mesh, vertices=index.n_vertices, shapes=index.n_shapes - 1,
                           simplices=index.n_simplices, host_index=fmt_bytes(host_index_bytes(index)))
                rows.append(row)
            del index

    header = ["mesh", "vertices", "shapes", "simplices", "backend", "frames", "containment f/s", "choice f/s",
              "blend f/s", "batch f/s", "default solve batch f/s", "blend kernel f/s", "blend floor f/s", "copy bandwidth", "candidates",
              "host index", "device index", "solve memory"]
    keys = ["mesh", "vertices", "shapes", "simplices", "backend", "frames", "contain", "choice", "blend", "batch", "fit_batch",
            "kernel",
            "floor", "bandwidth", "candidates", "host_index", "device_index", "solve_mem"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(f"{row[k]:,}" if isinstance(row[k], int) else str(row[k]) for k in keys) + " |")
    print()
    print("containment = span projection + containing simplices + hull projection; choice = reproduced points + "
          "neighbour-fit costs + choice along time; blend = dense blend, NumPy in and out (for Warp: upload, "
          "kernel, float32 download); batch = the whole take end to end through pipeline.solve on WarpStages "
          "(markers up once, every stage and the blend on the device, results and float32 vertices down once; "
          "best of 3); default solve batch = the same for the default solve (the neighbourhood fit, 0.5 / 1 mm "
          "noise given: the filter, the fit's inverses, its three kernels, float32 vertices down; each repeat a "
          "new take); blend kernel = the Warp kernel alone on device-resident inputs; blend floor = "
          "copy bandwidth / (float32 output + distinct shape rows read per frame). The NumPy baseline is timed on "
          f"{args.baseline_frames} frames spread over the take.")
    for line in builds:
        print(f"- built {line}")
    for line in skipped:
        print(f"- skipped {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
