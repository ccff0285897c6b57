"""The capture options of ``lgi solve``: reading any take format, stabilising, gap filling, USD output.

Kept here so that ``lgi_gpu/cli.py`` only calls :func:`add_take_options`, :func:`read_take_for_solve`
and :func:`write_take_outputs`.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

__all__ = ["add_take_options", "read_take_for_solve", "write_take_outputs"]

DATASET_UNITS = "cm"  # the ICT face and the embedded dataset
UNITS_PER_MM = 0.1


def add_take_options(parser) -> None:
    """Add the take-reading and output options to the ``solve`` parser."""
    parser.add_argument("--mapping", help="JSON or CSV mapping the take's marker labels to the index's bundles "
                                          "(a label mapped to null / an empty field is ignored)")
    parser.add_argument("--units", choices=("mm", "cm", "m"),
                        help="units of the take's coordinates (default: what the file states; C3D default mm; "
                             "CSV/NPZ without a statement: the dataset's cm)")
    parser.add_argument("--fps", type=float, help="frame rate (default: the file's; 30 if it has none)")
    parser.add_argument("--stabilise", action="store_true",
                        help="remove the rigid head motion (align each frame to the neutral on the least-moving "
                             "markers, weighted by how non-rigid each is in the dataset)")
    parser.add_argument("--fill-gaps", type=int, metavar="N", default=None,
                        help="fill missing markers: gaps of <= N frames by interpolation, longer ones rigidly "
                             "from neighbouring markers (default: leave gaps to the solve)")
    parser.add_argument("--fill-method", choices=("linear", "cubic"), default="cubic",
                        help="interpolation of short gaps with --fill-gaps")
    parser.add_argument("--head-motion", metavar="CSV", help="with --stabilise: write the head motion removed, per frame")
    parser.add_argument("--usd", metavar="PATH", help="also write the solved frames as one animated USD mesh")
    parser.add_argument("--usd-head", action="store_true",
                        help="with --stabilise and --usd: animate the mesh's parent Xform with the head motion "
                             "removed, so the face moves with the head as captured")


def read_take_for_solve(index, args, log=print):
    """The ``--markers`` take as the index's bundles, stabilised and gap-filled as the options ask."""
    from lgi_gpu.capture.takes import read_take

    if getattr(args, "head_motion", None) and not getattr(args, "stabilise", False):
        raise ValueError("--head-motion needs --stabilise (there is no head motion to write otherwise)")
    if getattr(args, "usd_head", False) and not (getattr(args, "stabilise", False) and getattr(args, "usd", None)):
        raise ValueError("--usd-head needs --stabilise and --usd")
    bundle_names = [str(n) for n in index.bundle_names]
    reference = np.asarray(index.bundle_points[0], dtype=np.float64)
    take = read_take(args.markers, bundle_names=bundle_names, mapping=getattr(args, "mapping", None),
                     units=getattr(args, "units", None), dataset_units=DATASET_UNITS,
                     fps=getattr(args, "fps", None), reference=reference)
    missing = 100.0 * (1.0 - take.present.mean())
    log(f"read {take.n_frames} frames of {len(bundle_names)} markers at {take.fps:g} fps from {args.markers} "
        f"({take.units}); {missing:.1f}% of samples missing")
    if getattr(args, "stabilise", False):
        from lgi_gpu.capture.stabilise import stabilise_take

        take = stabilise_take(take, index)
        log(take.head_motion.summary(UNITS_PER_MM))
    if getattr(args, "fill_gaps", None) is not None:
        from dataclasses import replace

        from lgi_gpu.capture.gaps import fill_gaps

        if args.fill_gaps < 0:
            raise ValueError(f"--fill-gaps must be >= 0 frames, got {args.fill_gaps}")
        filled, report = fill_gaps(take.markers, max_short=args.fill_gaps, method=args.fill_method,
                                   reference=reference)
        take = replace(take, markers=filled)
        log(report.summary())
    return take


def write_head_motion_csv(path, motion, units_per_mm: float = UNITS_PER_MM) -> Path:
    """Per frame: rotation angle (degrees), rotation vector (degrees), translation (mm), RMS (mm), valid."""
    from scipy.spatial.transform import Rotation

    from lgi_gpu.export import write_bytes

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
        from lgi_gpu.export import write_usd

        head = take.head_motion.usd_transforms() if getattr(args, "usd_head", False) else None
        path = write_usd(args.usd, result.vertices, index.faces, index.uv, index.face_uv, fps=take.fps,
                         meters_per_unit=0.01 if DATASET_UNITS == "cm" else 1.0, head_transforms=head)
        log(f"wrote {result.n_frames} frames at {take.fps:g} fps to {path}")
