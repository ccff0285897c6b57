"""``lgi`` subcommands of the capture workflow: ``layout-from-take``, ``fit-actor``, ``rig``.

Registered by :func:`lgi_gpu.cli.main.build_parser`.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lgi_gpu.capture.actor_fit import fit_actor_neutral, fit_actor_to_take, retarget_dataset
from lgi_gpu.capture.layout_from_take import layout_from_points
from lgi_gpu.capture.rig import DEFAULT_COMBINATIONS, build_actor_rig, parse_combinations, write_rig
from lgi_gpu.capture.takes import UNITS_IN_METRES, read_take
from lgi_gpu.cli.arguments import number, whole
from lgi_gpu.cli.common import DEFAULT_POSES, UNITS_PER_MM, add_backend_option
from lgi_gpu.core.index import load_index
from lgi_gpu.datasets.ict import default_dataset, load_ict_face
from lgi_gpu.datasets.layouts import load_layout, save_layout
from lgi_gpu.datasets.obj_folder import read_face_area, read_obj, write_face_area, write_obj
from lgi_gpu.io.atomic import atomic_open
from lgi_gpu.io.export import write_npz

__all__ = ["add_parser"]


def _keyword_default(function, name: str):
    """The default of ``function``'s keyword ``name``: the one place that default is written."""
    return inspect.signature(function).parameters[name].default


def _dataset_units(args, option: str, name: str) -> dict:
    """``{name: value in dataset units}`` of an mm option given, else {} (the function's own default)."""
    value = getattr(args, option)
    return {} if value is None else {name: value * UNITS_PER_MM}


#: What to run after ``lgi fit-actor --dataset-out``, in order (printed by it and in the folder's README.txt).
WORKFLOW = ("the workflow from here: 1. lgi fit-actor (done), 2. lgi build --dataset {folder} --layout {layout} "
            "--out actor_index.npz (reads the folder's face area), 3. lgi solve --index actor_index.npz --markers "
            "TAKE --stabilise --out result.npz, 4. lgi render / lgi report on the result")


def _landmarks(args) -> dict | None:
    """``--landmarks``: a JSON object, marker name -> ICT (or --neutral) vertex id."""
    if not getattr(args, "landmarks", None):
        return None
    path = Path(args.landmarks)
    try:
        pairs = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"--landmarks {args.landmarks}: cannot read it ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"--landmarks {args.landmarks}: not valid JSON ({exc.msg}, line {exc.lineno}); expected "
                         '{"marker": vertex, ...}') from None
    if not isinstance(pairs, dict) or not all(isinstance(v, int) and not isinstance(v, bool) for v in pairs.values()):
        raise ValueError(f"--landmarks {args.landmarks}: expected a JSON object of marker name -> vertex number, "
                         'e.g. {"nose_tip": 3120, "chin": 2310, "forehead_c": 1880}')
    return pairs


def _alignment_line(fit) -> str:
    alignment = fit.alignment
    if alignment is None:
        return ""
    how = ("from the pose given" if alignment.n_starts == 1 else
           f"best of {alignment.n_starts} starting poses ({alignment.start}), robust ICP")
    return f"aligned to the face area ({how}); "


def _read_frame(args):
    take = read_take(args.take, mapping=args.mapping, units=args.units)
    if not -take.n_frames <= args.frame < take.n_frames:
        raise ValueError(f"{args.take}: --frame {args.frame} is outside the take's {take.n_frames} frames")
    return take, take.markers[args.frame]


def cmd_layout_from_take(args) -> int:
    take, points = _read_frame(args)
    face = load_ict_face()
    if args.neutral:
        vertices, faces, _, _ = read_obj(args.neutral)
        if faces is None:
            raise ValueError(f"{args.neutral}: the neutral has no faces")
        # The face area: the folder's face_area.json, else the ICT one on the ICT topology (a fitted
        # actor), else the whole mesh.
        region = read_face_area(Path(args.neutral).parent, len(vertices))
        if region is None and len(vertices) == face.n_vertices:
            region = face.narrow_face_vertex_count
    else:
        vertices, faces, region = face.neutral, face.faces, face.narrow_face_vertex_count
    fit = layout_from_points(points, take.bundle_names, vertices, faces, marker_region=region,
                             landmarks=_landmarks(args), snap_to_vertex=args.snap,
                             **_dataset_units(args, "max_distance_mm", "max_distance"))
    save_layout(fit.layout, args.out)
    d = fit.distances / UNITS_PER_MM
    print(f"wrote {args.out}: {fit.layout.n_bundles} bundles from frame {args.frame} of {args.take}; "
          f"{_alignment_line(fit)}distance to the surface after alignment median {np.median(d):.2f} mm, "
          f"max {d.max():.2f} mm")
    if fit.far:
        print(fit.far_summary())
    return 0


def cmd_fit_actor(args) -> int:
    face = load_ict_face()
    take, points = _read_frame(args)
    if args.layout:
        layout = load_layout(args.layout, n_vertices=face.n_vertices)
        order = [take.bundle_names.index(n) if n in take.bundle_names else -1 for n in layout.names]
        missing = [n for n, k in zip(layout.names, order) if k < 0]
        if missing:
            raise ValueError(f"{args.take}: no marker for the layout's bundles {missing[:8]}")
        fit = fit_actor_neutral(points[order], layout, **_dataset_units(args, "noise_mm", "noise"))
    else:
        fit = fit_actor_to_take(points, take.bundle_names, landmarks=_landmarks(args),
                                **_dataset_units(args, "noise_mm", "noise"),
                                **_dataset_units(args, "max_distance_mm", "max_distance"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_obj(out / "neutral.obj", fit.neutral, face.faces, uv=face.uv, face_uv=face.face_uv)
    save_layout(fit.layout, out / "layout.json")
    write_npz(out / "actor.npz", neutral=fit.neutral, coefficients=fit.coefficients, rotation=fit.rotation,
              translation=fit.translation, residual=fit.residual)
    fitted = int((~np.isnan(fit.residual).any(axis=1)).sum())
    print(f"fitted {len(fit.coefficients)} identity coefficients to {fitted} of {fit.layout.n_bundles} markers: "
          f"residual RMS {fit.rms() / UNITS_PER_MM:.2f} mm; wrote {out}/neutral.obj, layout.json, actor.npz")
    if fit.far:
        listing = ", ".join(f"{name} {mm:.1f} mm" for name, mm in fit.far[:12])
        print(f"{len(fit.far)} markers lie off the face area (accepted, each bundle on the nearest point of the area, "
              f"the marker's offset from it kept in layout.json; those on the skin outside it are left out of the "
              f"identity fit): {listing}")
    if args.dataset_out:

        dataset = retarget_dataset(default_dataset(n_poses=args.poses), fit.neutral)
        folder = Path(args.dataset_out)
        folder.mkdir(parents=True, exist_ok=True)
        write_obj(folder / "neutral.obj", dataset.neutral, dataset.faces, uv=dataset.uv, face_uv=dataset.face_uv)
        for name, shape in tqdm(list(zip(dataset.names, dataset.shapes)), desc="writing shape OBJs", unit="shape",
                                disable=args.quiet):
            write_obj(folder / f"{name}.obj", dataset.neutral + shape, dataset.faces)
        write_face_area(folder, dataset.marker_region, dataset.n_vertices)
        workflow = WORKFLOW.format(folder=folder, layout=out / "layout.json")
        with atomic_open(folder / "README.txt", "w", encoding="utf-8") as stream:
            stream.write("The default dataset's displacements on the fitted neutral, one OBJ per shape; face_area.json "
                         f"holds the face area (the first {dataset.marker_region} vertices), which lgi build reads.\n"
                         + workflow.replace(", ", ",\n") + "\n")
        print(f"wrote the default dataset ({dataset.n_shapes} shapes) on the fitted neutral and its face area "
              f"(face_area.json) to {folder}")
        print(workflow)
    else:
        print(WORKFLOW.format(folder="DATASET_FOLDER", layout=out / "layout.json")
              + " (give --dataset-out DATASET_FOLDER to write the actor's dataset for step 2)")
    return 0


def cmd_rig(args) -> int:
    index = load_index(args.index)
    combinations = parse_combinations(args.combinations) if args.combinations is not None else DEFAULT_COMBINATIONS
    singles = [s.strip() for s in args.singles.split(",") if s.strip()] if args.singles else None
    rig = build_actor_rig(index, combinations=combinations, singles=singles, backend=args.backend,
                          progress=not args.quiet)
    paths = write_rig(rig, args.out, index.faces, index.uv, index.face_uv)
    print(f"wrote {len(paths['blendshapes'])} actor blendshapes and {len(paths['correctives'])} correctives to "
          f"{args.out} (OBJ + {paths['npz'].name}); bundle residual max "
          f"{rig.template_residual.max() / UNITS_PER_MM:.2e} mm")
    summary = {rig.combination_name(c): float(np.linalg.norm(rig.correctives[c], axis=1).max() / UNITS_PER_MM)
               for c in range(len(rig.combinations))}
    if summary and not args.quiet:
        print("largest corrective displacement (mm): " + json.dumps({k: round(v, 2) for k, v in summary.items()}))
    return 0


def add_parser(sub) -> None:
    noise_mm = _keyword_default(fit_actor_neutral, "noise") / UNITS_PER_MM

    def take_args(p, max_distance_mm: float, why: str = ""):
        p.add_argument("--take", required=True, help="C3D, TRC, CSV or NPZ take")
        p.add_argument("--frame", type=int, default=0, help="a frame where the actor holds the neutral pose")
        p.add_argument("--mapping", help="JSON/CSV renaming the take's labels (null: leave a label out)")
        p.add_argument("--units", choices=tuple(UNITS_IN_METRES),
                       help="units of the take (default: what the file says)")
        p.add_argument("--max-distance-mm", type=number(0.0, strict=True), default=None,
                       help=f"refuse markers farther than this from the face area after alignment (default "
                            f"{max_distance_mm:g}{why}; those beyond 3 mm are accepted and named)")
        p.add_argument("--landmarks", metavar="JSON",
                       help='marker name -> mesh vertex pairs, e.g. {"nose_tip": 3120, ...}: one more starting pose '
                            "for the alignment (at least 3 pairs; rarely needed)")

    p = sub.add_parser("layout-from-take", help="a bundle layout from a neutral-pose frame of a take")
    take_args(p, _keyword_default(layout_from_points, "max_distance") / UNITS_PER_MM)
    p.add_argument("--neutral", help="the actor's neutral OBJ (default: the ICT neutral); its face area is the "
                                      "folder's face_area.json, else the ICT face area on the ICT topology")
    p.add_argument("--snap", action="store_true", help="put each bundle on its nearest vertex")
    p.add_argument("--out", default="layout.json")
    p.set_defaults(func=cmd_layout_from_take)

    p = sub.add_parser("fit-actor", help="fit an actor's neutral (ICT identity modes) to a neutral-pose frame")
    # The face area is fitted too: a forehead marker 9 mm above the actor's area can be a few mm farther
    # from the fitted one (measured up to 10.2 mm for a marker 8.8 mm off).
    take_args(p, _keyword_default(fit_actor_to_take, "max_distance") / UNITS_PER_MM,
              ", with room for the fitted face area's own error")
    p.add_argument("--layout", help="where the markers sit on the ICT face, if known (default: found with the fit)")
    p.add_argument("--noise-mm", type=number(0.0, strict=True), default=None,
                   help=f"marker noise: weighs the data against the prior (default {noise_mm:g})")
    p.add_argument("--out", default="actor", help="folder for neutral.obj, layout.json, actor.npz")
    p.add_argument("--dataset-out", help="also write the default dataset on the fitted neutral here (OBJ folder)")
    p.add_argument("--poses", type=whole(1), default=DEFAULT_POSES,
                   help="with --dataset-out: range-of-motion poses (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_fit_actor)

    p = sub.add_parser("rig", help="actor-specific blendshapes and correctives from the ICT template rig")
    p.add_argument("--index", required=True, help="the actor's index")
    p.add_argument("--out", default="rig")
    p.add_argument("--combinations", help="e.g. 'noseSneer_L+mouthUpperUp_L,jawOpen+mouthFunnel' "
                                          "(default: a set of common pairs and triples)")
    p.add_argument("--singles", help="comma-separated template shapes to reconstruct (default: all 53)")
    add_backend_option(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_rig)
