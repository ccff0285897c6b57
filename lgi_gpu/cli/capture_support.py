"""The capture options of ``lgi solve``: reading any take format, stabilising, gap filling, USD output.

Kept here so that ``lgi_gpu/cli/main.py`` only calls :func:`add_take_options`, :func:`read_take_for_solve`
and :func:`write_take_outputs`.
"""

from __future__ import annotations

import csv
import inspect
import io
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from lgi_gpu.capture.gaps import fill_gaps
from lgi_gpu.capture.stabilise import stabilise_take
from lgi_gpu.capture.takes import DATASET_UNITS, UNITS_IN_METRES, markers_to_skin, read_take_for_index
from lgi_gpu.cli.arguments import number, whole
from lgi_gpu.cli.common import UNITS_PER_MM, refuse_overwriting_inputs, warn_unless_npz_name
from lgi_gpu.io.export import write_bytes, write_usd

__all__ = ["add_take_options", "add_reading_options", "read_take_for_solve", "write_take_outputs", "check_solve_paths",
           "refuse_overwriting_inputs", "warn_empty_frames", "check_take_frame", "take_result_arrays",
           "read_take_for_view"]
#: A sample farther than this share of the face's extent outside its bundle's cloud is "far outside".
FAR_OUTSIDE_SHARE = 0.05
#: A take where more than this share of the present samples are far outside is refused.
FAR_OUTSIDE_LIMIT = 0.5


def check_solve_paths(args) -> None:
    """``lgi solve`` / ``solve-set``, before any work: every output can be written and none is an input."""
    tag = getattr(args, "tag", None)
    inputs = {"--index": args.index, "--markers": args.markers, "--mapping": getattr(args, "mapping", None),
              "--jaw": getattr(args, "jaw", None), "--tag": tag[1:] if tag and tag.startswith("@") else None}
    files = {"--out": args.out, "--usd": getattr(args, "usd", None), "--head-motion": getattr(args, "head_motion", None)}
    refuse_overwriting_inputs(inputs, files, {"--obj-dir": getattr(args, "obj_dir", None)})
    warn_unless_npz_name(args.out, "--out", " (meshes: --obj-dir, --usd)")


def warn_empty_frames(take, out, warn) -> np.ndarray:
    """Warn about the frames without any marker (they come out as the neutral face); their (F,) mask."""
    empty = ~take.present.any(axis=1)
    if empty.any():
        frames = np.flatnonzero(empty)
        shown = ", ".join(str(int(f)) for f in frames[:8]) + (", ..." if frames.size > 8 else "")
        warn(f"{frames.size} of {take.n_frames} frames of {take.path} have no marker at all (frames {shown}): "
             f"they come out as the neutral face, marked True in {out}'s 'empty_frames'")
    return empty


def _similarity(points: np.ndarray, reference: np.ndarray):
    """Scale s, rotation angle (degrees) and offset of the best fit ``reference ~ s R points + t``."""
    mp, mr = points.mean(axis=0), reference.mean(axis=0)
    p, r = points - mp, reference - mr
    u, sigma, vt = np.linalg.svd(r.T @ p)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = u @ np.diag([1.0, 1.0, d]) @ vt
    variance = float(np.sum(p ** 2))
    scale = float((sigma * [1.0, 1.0, d]).sum() / variance) if variance > 0 else 1.0
    angle = float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))
    return scale, angle, mp - mr


def _face_box(index):
    clouds = np.asarray(index.bundle_points, dtype=np.float64)  # (S + 1, J, 3)
    reference = clouds[0]
    centre = 0.5 * (reference.min(axis=0) + reference.max(axis=0))
    extent = float(np.linalg.norm(reference.max(axis=0) - reference.min(axis=0))) or 1.0
    return clouds, reference, centre, extent


def check_take_frame(take, index, *, stabilised: bool = False) -> None:
    """Refuse a take whose markers cannot be this index's face as they stand, saying why and what to do.

    When most present samples lie far outside every cloud of their bundle, a similarity fit of the
    markers to the neutral tells wrong units (a scale) from another coordinate frame (an offset or
    rotation).
    """
    clouds, reference, centre, extent = _face_box(index)
    markers = take.markers
    present = take.present
    low, high = clouds.min(axis=0), clouds.max(axis=0)  # (J, 3) each bundle's cloud box
    outside = np.linalg.norm(np.maximum(low - markers, 0) + np.maximum(markers - high, 0), axis=2)
    far = present & (outside > FAR_OUTSIDE_SHARE * extent)
    share = far.sum() / max(int(present.sum()), 1)
    if share <= FAR_OUTSIDE_LIMIT:
        return
    frames = [f for f in np.flatnonzero(present.sum(axis=1) >= 3)]
    frames = frames[:: max(1, len(frames) // 50)]
    fits = [_similarity(markers[f, present[f]], reference[present[f]]) for f in frames]
    if not fits:
        return  # too few markers per frame to tell; refused elsewhere
    scale = float(np.median([1.0 / s if s > 0 else np.inf for s, _, _ in fits]))  # the markers' size / the face's
    angle = float(np.median([a for _, a, _ in fits]))
    offset = float(np.median([np.linalg.norm(t) for _, _, t in fits])) / UNITS_PER_MM
    head = (f"{take.path}: {100 * share:.0f} % of the present marker samples lie far (> "
            f"{FAR_OUTSIDE_SHARE * extent / UNITS_PER_MM:.0f} mm) outside every cloud of their bundle")
    if not 0.85 < scale < 1.0 / 0.85:
        hint = " (2.54: inches)" if abs(scale - 2.54) < 0.15 or abs(scale - 1 / 2.54) < 0.03 else ""
        raise ValueError(
            f"{head}: the markers are about {scale:.2g} times the size of the index's face{hint} after reading them as "
            f"{take.units}: wrong units? give --units mm|cm|m, or convert the take to one of them "
            f"(the index is in {DATASET_UNITS}); --skip-frame-check solves anyway")
    if stabilised:
        raise ValueError(
            f"{head}, even after --stabilise: the take's face is not the index's (another actor or layout?); "
            "build an index for this actor (lgi fit-actor), or --skip-frame-check to solve anyway")
    raise ValueError(
        f"{head}: the take is offset about {offset:.0f} mm and turned {angle:.0f} degrees from the index's face: another "
        "coordinate frame (head motion, the capture volume's origin); --stabilise aligns every frame to the "
        "neutral; --skip-frame-check solves anyway")


def add_reading_options(parser) -> None:
    """``--mapping`` and ``--units``: how :func:`lgi_gpu.capture.takes.read_take_for_index` reads a take."""
    parser.add_argument("--mapping", help="JSON or CSV mapping the take's marker labels to the index's bundles "
                                          "(a label mapped to null / an empty field is ignored)")
    parser.add_argument("--units", choices=tuple(UNITS_IN_METRES),
                        help="units of the take's coordinates (default: what the file states; C3D default mm; "
                             f"CSV/NPZ without a statement: the dataset's {DATASET_UNITS})")


def add_take_options(parser) -> None:
    """Add the take-reading and output options to the ``solve`` parser."""


    add_reading_options(parser)

    parser.add_argument("--fps", type=number(0.0, strict=True),
                        help="frame rate (default: the file's; 30 if it has none)")
    parser.add_argument("--stabilise", action="store_true",
                        help="remove the rigid head motion (align each frame to the neutral on the least-moving "
                             "markers, weighted by how non-rigid each is in the dataset)")
    parser.add_argument("--fill-gaps", type=whole(0), metavar="N", default=None,
                        help="fill missing markers: gaps of <= N frames by interpolation, longer ones rigidly "
                             "from neighbouring markers (default: leave gaps to the solve)")
    parser.add_argument("--fill-method", choices=("linear", "cubic"),
                        default=inspect.signature(fill_gaps).parameters["method"].default,
                        help="interpolation of short gaps with --fill-gaps (default %(default)s)")
    parser.add_argument("--head-motion", metavar="CSV", help="with --stabilise: write the head motion removed, per frame")
    parser.add_argument("--usd", metavar="PATH", help="also write the solved frames as one animated USD mesh")
    parser.add_argument("--skip-frame-check", action="store_true",
                        help="solve even when most markers lie far outside the index's clouds (refused otherwise "
                             "as wrong units or another coordinate frame)")
    parser.add_argument("--usd-head", action="store_true",
                        help="with --stabilise and --usd: animate the mesh's parent Xform with the head motion "
                             "removed, so the face moves with the head as captured")


def read_take_for_solve(index, args, log=print, *, on_skin: bool = True):
    """The ``--markers`` take as the index's bundles, stabilised and gap-filled as the options ask.

    ``on_skin``: the markers off the marker region moved onto the skin point under them, in the index's
    frame (after ``--stabilise``), as :func:`lgi_gpu.capture.takes.read_take_for_index` does; False
    leaves them where they were captured (a caller that removes a head motion itself).
    """

    if getattr(args, "head_motion", None) and not getattr(args, "stabilise", False):
        raise ValueError("--head-motion needs --stabilise (there is no head motion to write otherwise)")
    if getattr(args, "usd_head", False) and not (getattr(args, "stabilise", False) and getattr(args, "usd", None)):
        raise ValueError("--usd-head needs --stabilise and --usd")
    take = read_take_for_index(index, args.markers, mapping=getattr(args, "mapping", None),
                               units=getattr(args, "units", None), fps=getattr(args, "fps", None), on_skin=False)
    reference = np.asarray(index.bundle_points[0], dtype=np.float64)
    missing = 100.0 * (1.0 - take.present.mean())
    log(f"read {take.n_frames} frames of {len(take.bundle_names)} markers at {take.fps:g} fps from {args.markers} "
        f"({take.units}); {missing:.1f}% of samples missing")
    if getattr(args, "stabilise", False):
        take = stabilise_take(take, index)
        log(take.head_motion.summary(UNITS_PER_MM))
    if on_skin:   # after the stabilisation, which fits the markers where they are
        take = replace(take, markers=markers_to_skin(index, take.markers, log, units_per_mm=UNITS_PER_MM))
    if not getattr(args, "skip_frame_check", False):
        check_take_frame(take, index, stabilised=bool(getattr(args, "stabilise", False)))
    if getattr(args, "fill_gaps", None) is not None:
        if args.fill_gaps < 0:
            raise ValueError(f"--fill-gaps must be >= 0 frames, got {args.fill_gaps}")
        filled, report = fill_gaps(take.markers, max_short=args.fill_gaps, method=args.fill_method,
                                   reference=reference)
        take = replace(take, markers=filled)
        log(report.summary())
    return take


def take_result_arrays(take) -> dict:
    """The arrays a result file keeps of a stabilised take: the markers solved from, in the dataset's
    frame (``stabilised_markers`` (F, J, 3); a marker off the face area at the skin point under it,
    :func:`lgi_gpu.capture.takes.markers_to_skin`), and the head motion removed (``head_rotations`` (F, 3, 3),
    ``head_translations`` (F, 3): ``captured = R stabilised + t``). Empty when the take was not
    stabilised (its markers are then the result's own frame already)."""
    motion = take.head_motion
    if motion is None:
        return {}
    return {"stabilised_markers": np.asarray(take.markers, dtype=np.float32),
            "head_rotations": np.asarray(motion.rotations, dtype=np.float64),
            "head_translations": np.asarray(motion.translations, dtype=np.float64)}


def read_take_for_view(index, path, result: dict, *, mapping=None, units=None, log=print) -> np.ndarray:
    """A take read for ``lgi render`` / ``lgi report`` as ``lgi solve`` reads it: any format, labels
    mapped, units detected. When the result was solved with ``--stabilise`` (it holds the head motion),
    that same motion is removed, so the markers sit on the stabilised surface.

    Returns
    -------
    (F, J, 3) float64 markers in the index's bundle order, dataset units, NaN where missing.
    """

    take = read_take_for_solve(index, SimpleNamespace(markers=str(path), mapping=mapping, units=units, fps=None,
                                                      stabilise=False, skip_frame_check=True), log=log, on_skin=False)
    markers = take.markers
    if "head_rotations" in result:
        rotations, translations = result["head_rotations"], result["head_translations"]
        if len(rotations) != len(markers):
            raise ValueError(f"{path}: {len(markers)} frames, but the result's head motion has {len(rotations)}; "
                             "give the take the result was solved from")
        markers = np.einsum("fji,fnj->fni", rotations, markers - translations[:, None])  # R^T (x - t)
        log(f"removed the head motion stored in the result from {path}'s markers")
    return markers_to_skin(index, markers, log=None)


def write_head_motion_csv(path, motion, units_per_mm: float = UNITS_PER_MM) -> Path:
    """Per frame: rotation angle (degrees), rotation vector (degrees), translation (mm), RMS (mm), valid."""


    path = Path(path)
    rotvec = np.degrees(Rotation.from_matrix(motion.rotations).as_rotvec())
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["frame", "rotation_deg", "rx_deg", "ry_deg", "rz_deg", "tx_mm", "ty_mm", "tz_mm",
                     "stable_rms_mm", "valid"])
    for f in range(motion.n_frames):
        t = motion.translations[f] / units_per_mm
        writer.writerow([f, f"{motion.rotation_degrees[f]:.6f}"] + [f"{v:.6f}" for v in rotvec[f]]
                        + [f"{v:.6f}" for v in t] + [f"{motion.rms[f] / units_per_mm:.6f}", int(motion.valid[f])])
    write_bytes(path, text.getvalue().encode())
    return path


def write_take_outputs(args, result, index, take, log=print) -> None:
    """``--usd`` and ``--head-motion`` outputs of a solve."""
    if getattr(args, "head_motion", None):
        if take.head_motion is None:
            raise ValueError("--head-motion needs --stabilise (there is no head motion to write otherwise)")
        path = write_head_motion_csv(args.head_motion, take.head_motion)
        log(f"wrote the head motion of {take.n_frames} frames to {path}")
    if getattr(args, "usd", None):
        head = take.head_motion.usd_transforms() if getattr(args, "usd_head", False) else None
        path = write_usd(args.usd, result.vertices, index.faces, index.uv, index.face_uv, fps=take.fps,
                         meters_per_unit=0.01 if DATASET_UNITS == "cm" else 1.0, head_transforms=head)
        log(f"wrote {result.n_frames} frames at {take.fps:g} fps to {path}")
