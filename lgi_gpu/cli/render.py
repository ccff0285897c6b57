"""``lgi render``: PNG/MP4 renders of results, with error heatmaps."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from lgi_gpu.cli.capture_support import read_take_for_view
from lgi_gpu.core.index import load_index
from lgi_gpu.viz import methods as m
from lgi_gpu.viz.render import (
    MeshRenderer,
    default_camera,
    frame_selection,
    per_vertex_errors_mm,
    read_result,
    read_truth,
    render_panels,
    write_png,
    write_video,
)


def cmd_render(args) -> int:
    start_time = time.perf_counter()
    index = load_index(args.index)
    result = read_result(args.result)
    vertices = result["vertices"]
    if vertices.shape[1] != index.n_vertices:
        raise ValueError(f"{args.result}: {vertices.shape[1]} vertices, but the index mesh has {index.n_vertices}")
    n_frames = vertices.shape[0]
    frames = frame_selection(args.frames, n_frames)
    markers = None
    if args.markers:  # read as lgi solve reads it; the solve's head motion removed if it stabilised

        markers = read_take_for_view(index, args.markers, result, mapping=args.mapping, units=args.units)
    elif "stabilised_markers" in result:  # the markers the solve was given, after head removal
        markers = np.asarray(result["stabilised_markers"], dtype=np.float64)
    if markers is not None and markers.shape[0] != n_frames:
        raise ValueError(f"{args.markers or args.result}: {markers.shape[0]} frames of markers, the result has "
                         f"{n_frames}")
    if markers is None and "present" in result:  # the bundles' surface points where markers were given
        markers = m.index_layout(index).positions(vertices)
        markers[~result["present"]] = np.nan

    truth = None
    if args.truth:
        truth = read_truth(args.truth)
    elif args.truth_take:
        take = m.embedded_take(index, args.truth_take, frames=n_frames, start=args.truth_start)
        truth = take.truth
    if truth is not None and truth.shape != vertices.shape:
        raise ValueError(f"ground truth has shape {truth.shape}, the result {vertices.shape}")

    methods = {"lgi": vertices}
    if args.baselines:
        if markers is None or not args.markers:
            raise ValueError("--baselines needs --markers: the baselines are solved from the same markers")
        print("solving the baselines on the same markers ...")
        solved = m.run_methods(index, markers[frames], methods=m.METHODS[1:])
        for key, value in solved.items():
            full = np.zeros((n_frames,) + vertices.shape[1:], np.float32)
            full[frames] = value["vertices"]
            methods[key] = full

    reference = None
    if args.heatmap:
        if args.error_against == "truth":
            if truth is None:
                raise ValueError("--heatmap against ground truth needs --truth or --truth-take "
                                 "(or --error-against a baseline with --baselines)")
            reference = truth
        else:
            if args.error_against not in methods:
                raise ValueError(f"--error-against {args.error_against} needs --baselines")
            reference = methods[args.error_against]
    vmax = args.vmax_mm
    if reference is not None and vmax is None:
        errs = per_vertex_errors_mm(vertices[frames][:, : index.marker_region], reference[frames][:, : index.marker_region])
        vmax = max(0.1, float(np.percentile(errs, 99)))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_panels = len(methods) + (1 if truth is not None and args.show_truth else 0)
    width = args.width
    with MeshRenderer(index.triangles, width=width, height=args.height, supersample=args.supersample) as renderer:
        camera = default_camera(index, index.marker_region, renderer.aspect, yaw=args.yaw, pitch=args.pitch)
        paths = []

        def images():
            for f in frames:
                panels = []
                for key, verts in methods.items():
                    errors = None
                    lines = [f"frame {int(f)}"]
                    if reference is not None and verts is not reference:
                        errors = per_vertex_errors_mm(verts[f], reference[f])
                        region_err = errors[: index.marker_region]
                        lines.append(f"mean {region_err.mean():.2f} mm, max {region_err.max():.2f} mm")
                    panels.append({"title": m.SHORT_LABELS.get(key, key) if n_panels > 1 else m.LABELS[key],
                                   "vertices": verts[f], "errors": errors, "lines": lines,
                                   "markers": markers[f] if markers is not None and not args.no_markers else None})
                if truth is not None and args.show_truth:
                    panels.append({"title": m.SHORT_LABELS["truth"], "vertices": truth[f], "lines": [f"frame {int(f)}"]})
                image = render_panels(renderer, camera, panels, vmax_mm=vmax, region=index.marker_region)
                paths.append(write_png(out / f"frame_{int(f):05d}.png", image))
                yield image

        if args.no_video:
            for _ in images():
                pass
        else:
            write_video(out / "take.mp4", images(), args.fps)
    print(f"wrote {len(paths)} PNG frames" + ("" if args.no_video else " and take.mp4") + f" to {out} "
          f"({n_panels} panel{'s' if n_panels > 1 else ''} each, {time.perf_counter() - start_time:.1f} s)"
          + (f"; heatmap 0 to {vmax:.2f} mm" if reference is not None else ""))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("render", help="offscreen renders of a solved take: PNG frames and an MP4",
                              description="Render the frames of a result NPZ (lgi solve) with the index "
                                          "file's mesh: shaded, with marker dots, optionally an error heatmap "
                                          "and the baselines side by side.")
    p.add_argument("--index", required=True, help="the index file the take was solved with")
    p.add_argument("--result", required=True, help="result NPZ from `lgi solve`")
    p.add_argument("--markers", help="the take it was solved from, any format lgi solve reads (C3D, TRC, CSV, NPZ), "
                                     "drawn as dots after the solve's head-motion removal; needed for --baselines "
                                     "(default: the stabilised markers the result stores, else the bundles' points)")
    p.add_argument("--mapping", help="with --markers: the mapping of the take's labels, as given to lgi solve")
    p.add_argument("--units", choices=("mm", "cm", "m"), help="with --markers: the take's units, as given to lgi solve")
    p.add_argument("--out", default="lgi_render", help="folder for frame_NNNNN.png and take.mp4")
    p.add_argument("--frames", help="START:STOP[:STEP] of the result's frames (default: all)")
    p.add_argument("--truth", help="ground-truth NPZ with (F, V, 3) 'vertices', for --heatmap")
    p.add_argument("--truth-take", help="ground truth from an embedded take through the ICT actor (as lgi demo "
                                        "makes it, e.g. S07-001)")
    p.add_argument("--truth-start", type=int, default=0, help="first frame of --truth-take (default 0)")
    p.add_argument("--show-truth", action="store_true", help="add a ground-truth panel")
    p.add_argument("--baselines", action="store_true", help="solve the baselines on --markers, side by side")
    p.add_argument("--heatmap", action="store_true", help="colour by per-vertex error (mm)")
    p.add_argument("--error-against", default="truth", choices=("truth",) + tuple(
        k for k in ("blendshape-dataset", "blendshape-ict", "rbf")), help="heatmap reference (default truth)")
    p.add_argument("--vmax-mm", type=float, help="error at the top of the colour bar (default: 99th percentile)")
    p.add_argument("--no-markers", action="store_true", help="do not draw marker dots")
    p.add_argument("--no-video", action="store_true", help="PNG frames only")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--width", type=int, default=480, help="panel width in pixels")
    p.add_argument("--height", type=int, default=560, help="panel height in pixels")
    p.add_argument("--supersample", type=int, default=2)
    p.add_argument("--yaw", type=float, default=0.0, help="camera yaw in degrees (positive: face's left)")
    p.add_argument("--pitch", type=float, default=0.0, help="camera pitch in degrees")
    p.set_defaults(func=cmd_render)
