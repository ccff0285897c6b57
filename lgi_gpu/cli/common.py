"""What the ``lgi`` subcommands share: their defaults, option groups, input loading and output checks.

Every default an option shows is read from where its parameter is defined (:class:`SolveParams`,
:class:`BuildParams`, the keyword defaults of :func:`lgi_gpu.core.pipeline.solve`,
:func:`lgi_gpu.datasets.ict.default_dataset` and :func:`lgi_gpu.evaluation.verify.verify_index`), so a default changed there
changes every command with it. Options in mm whose function takes dataset units default to None: the
function's own default then applies, and the help shows it in mm.
Both :mod:`lgi_gpu.cli.main` and the modules adding subcommands import this module; it imports none of them.
"""

from __future__ import annotations

import inspect
import os
import sys
from pathlib import Path

import numpy as np

from lgi_gpu.cli.arguments import number, whole
from lgi_gpu.core.backends import BACKENDS
from lgi_gpu.core.pipeline import SOLVE_METHODS, BuildParams, SolveParams, solve
from lgi_gpu.datasets.ict import default_dataset
from lgi_gpu.datasets.layouts import default_layout
from lgi_gpu.datasets.layouts import load_layout as read_layout
from lgi_gpu.datasets.obj_folder import load_obj_folder
from lgi_gpu.evaluation.verify import verify_index
from lgi_gpu.io.atomic import check_output_dir, check_output_file
from lgi_gpu.io.export import write_obj_sequence

__all__ = ["SOLVE_DEFAULTS", "BUILD_DEFAULTS", "DEFAULT_BACKEND", "DEFAULT_POSES", "VERIFY_THRESHOLD",
           "UNITS_PER_MM", "WEIGHT_METHODS", "add_backend_option", "add_dataset_options", "add_method_options",
           "add_weight_options", "add_workers_option", "add_solve_io_options", "add_temporal_weight_option",
           "load_dataset", "load_layout", "check_build_paths", "refuse_overwriting_inputs", "warn",
           "warn_unless_npz_name",
           "check_finite_vertices", "warn_static_bundles", "write_frame_objs"]

SOLVE_DEFAULTS = SolveParams()
BUILD_DEFAULTS = BuildParams()
DEFAULT_BACKEND: str = inspect.signature(solve).parameters["backend"].default
DEFAULT_POSES: int = inspect.signature(default_dataset).parameters["n_poses"].default
VERIFY_THRESHOLD: float = inspect.signature(verify_index).parameters["threshold"].default  # dataset units
#: Dataset units per millimetre: the ICT face and the embedded dataset are in centimetres.
UNITS_PER_MM: float = SOLVE_DEFAULTS.units_per_mm
WEIGHT_METHODS = ("exact", "moderngl", "opencl", "auto")  # BuildParams.weight_method's values


# ------------------------------------------------------------------------------------ option groups

def add_backend_option(p) -> None:
    """``--backend``, defaulting to :func:`lgi_gpu.core.pipeline.solve`'s."""
    p.add_argument("--backend", default=DEFAULT_BACKEND, choices=BACKENDS, help="default %(default)s")


def add_dataset_options(p) -> None:
    """``--dataset``, ``--layout`` and ``--poses`` of the commands that build from a dataset."""
    p.add_argument("--dataset", default="default", help="'default' (embedded ICT) or a folder of OBJ files")
    p.add_argument("--layout", default="default", help="'default' or a layout JSON/CSV")
    p.add_argument("--poses", type=whole(1), default=DEFAULT_POSES,
                   help="range-of-motion poses in the default dataset (default %(default)s)")


def add_weight_options(p) -> None:
    """``--weights`` and ``--weight-resolution``: :class:`BuildParams`' natural-neighbour weights."""
    p.add_argument("--weights", default=BUILD_DEFAULTS.weight_method, choices=WEIGHT_METHODS,
                   help="natural-neighbour weights: exact Sibson, or rasterised in UV by GL/OpenCL "
                        "(default %(default)s)")
    p.add_argument("--weight-resolution", type=whole(1), default=BUILD_DEFAULTS.weight_resolution,
                   help="UV raster size for moderngl/opencl (default %(default)s)")


def add_workers_option(p, help_text: str) -> None:
    """``--workers``: processes of an index build (0: every core), :func:`lgi_gpu.core.pipeline.build_index`'s."""
    p.add_argument("--workers", type=whole(0), default=0, help=help_text)


def add_solve_io_options(p, index_help: str | None = None) -> None:
    """``--index``, ``--markers``, ``--out``, ``--obj-dir`` and ``--obj-every`` of the solve commands."""
    p.add_argument("--index", required=True, help=index_help)
    p.add_argument("--markers", required=True, help="C3D, TRC, CSV or NPZ take, NaN/occluded = missing")
    p.add_argument("--out", default="result.npz")
    p.add_argument("--obj-dir", help="also write one OBJ per frame here")
    p.add_argument("--obj-every", type=whole(1), default=1, help="with --obj-dir: every Nth frame")


def add_temporal_weight_option(p, what: str = "") -> None:
    """``--temporal-weight``: :attr:`SolveParams.temporal_weight` of the paper's solve."""
    p.add_argument("--temporal-weight", type=number(0.0), default=SOLVE_DEFAULTS.temporal_weight,
                   help=f"{what}cost (dataset units) of a simplex sharing no shape with the previous frame's "
                        "(default %(default)s)")


def add_method_options(p) -> None:
    """``--method``, ``--depth-axis``, ``--no-temporal-filter``, ``--motion-scale``, ``--mode-weight`` and
    ``--no-gap-estimates``: :class:`SolveParams`' choices."""
    p.add_argument("--method", choices=SOLVE_METHODS, default=SOLVE_DEFAULTS.method,
                   help="fit (default): every shape fitted to each marker's neighbourhood, weighted by the noise, "
                        "on markers filtered over time; paper: the paper's tets, exact through every marker")
    p.add_argument("--depth-axis", type=int, choices=(0, 1, 2), default=SOLVE_DEFAULTS.depth_axis,
                   help="the capture's depth axis (x=0, y=1, z=2; default %(default)s)")
    p.add_argument("--no-temporal-filter", action="store_false", dest="temporal_filter",
                   default=SOLVE_DEFAULTS.temporal_filter, help="fit each frame alone (no Kalman smoothing)")
    p.add_argument("--motion-scale", type=number(0.0, strict=True), default=SOLVE_DEFAULTS.motion_scale,
                   help="the filter's motion density as a multiple of each marker's most likely one: above 1 it "
                        "smooths less, the fit's shape prior denoising the rest (default %(default)s)")
    p.add_argument("--mode-weight", type=number(0.0, maximum=1.0), default=SOLVE_DEFAULTS.mode_weight,
                   help="the filter's blend, 0 to 1, of the markers smoothed together in the dataset's shape modes "
                        "(less lag in fast expressions) and of each marker smoothed alone (default %(default)s)")
    p.add_argument("--no-gap-estimates", action="store_false", dest="gap_estimates", default=SOLVE_DEFAULTS.gap_estimates,
                   help="leave occluded markers out of the fit (default: filled with the filter's estimate, "
                        "weighted by its variance, so markers dropping out or coming back do not pop)")


# ------------------------------------------------------------------------------------ inputs

def load_dataset(spec: str, poses: int, progress: bool = False):
    """``--dataset``: the embedded default with ``poses`` poses, or an OBJ folder (a bar while it reads)."""
    if spec == "default":
        return default_dataset(n_poses=poses)
    path = Path(spec)
    if not path.is_dir():
        raise ValueError(f"--dataset {spec!r} is neither 'default' nor a folder of OBJ files")

    return load_obj_folder(path, progress=progress)


def load_layout(spec: str, dataset):
    """``--layout``: the default layout of ``dataset``, or a layout file on its vertices."""

    if spec == "default":
        return default_layout(dataset)
    return read_layout(spec, n_vertices=dataset.n_vertices)


def check_build_paths(args) -> None:
    """Before any work: ``--out`` is a writable file path that is none of the build's inputs."""
    inputs = {"--layout": None if args.layout == "default" else args.layout,
              "--tags-file": getattr(args, "tags_file", None),
              "--rig": None if getattr(args, "rig", "actor") == "actor" else getattr(args, "rig", None)}
    if args.dataset != "default" and Path(args.dataset).is_dir():
        for obj in sorted(Path(args.dataset).glob("*.obj")):
            inputs[f"--dataset file {obj.name}"] = str(obj)
    refuse_overwriting_inputs(inputs, {"--out": args.out}, {})
    warn_unless_npz_name(args.out, "--out")


def warn_unless_npz_name(path, option: str, hint: str = "") -> None:
    """Warn when an output that is always an NPZ archive is given another name (``--out take.obj``):
    numpy reads it whatever its name, but a TD or a pipeline tool going by the name would not."""
    if path is not None and Path(path).suffix.lower() != ".npz":
        warn(f"{option} {str(path)!r} is written as an NPZ archive (numpy.load and lgi read it), whatever its "
             f"name; name it .npz{hint}")


# ------------------------------------------------------------------------------------ outputs

def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(os.path.abspath(a)) == os.path.realpath(os.path.abspath(b))


def refuse_overwriting_inputs(inputs: dict, files: dict, folders: dict) -> None:
    """Before any work: refuse an output that is an input or another output, then check that every
    output file and folder can be written. ``inputs``, ``files`` and ``folders`` map an option to a path
    (None: not given)."""

    outputs = {**{k: v for k, v in files.items() if v is not None},
               **{k: v for k, v in folders.items() if v is not None}}
    for option, path in outputs.items():
        if not str(path).strip():
            raise ValueError(f"{option} is empty: give a {'folder' if option in folders else 'file'} path")
        for source, given in inputs.items():
            if given is not None and str(given).strip() and _same_file(path, given):
                raise ValueError(f"{option} {str(path)!r} is the input {source}: it would be overwritten; "
                                 "write the output to another path")
    names = list(outputs)
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            if _same_file(outputs[names[a]], outputs[names[b]]):
                raise ValueError(f"{names[a]} and {names[b]} are the same path {str(outputs[names[a]])!r}: "
                                 "give each output its own")
    for option, path in files.items():
        if path is not None:
            check_output_file(path, option)
    for option, path in folders.items():
        if path is not None:
            check_output_dir(path, option)



def warn(message: str) -> None:
    """A warning line on stderr, ``lgi: warning: ...``."""
    print(f"lgi: warning: {message}", file=sys.stderr)


def check_finite_vertices(vertices, path) -> None:
    """Refuse to write an output whose meshes hold NaN or infinite values (never NaN in an output)."""
    vertices = np.asarray(vertices)
    if vertices.size and not np.all(np.isfinite(vertices)):
        frames = np.flatnonzero(~np.isfinite(vertices).all(axis=tuple(range(1, vertices.ndim))))
        raise ValueError(f"{path} not written: the solve gave NaN or infinite vertices in {frames.size} frames (first "
                         f"{int(frames[0])}); the index or the markers are broken: check the index with lgi verify")


def warn_static_bundles(dataset, layout) -> np.ndarray:
    """Warn when some bundles are moved by no dataset shape; return the (J,) bool mask of those."""
    moved = np.abs(layout.positions(dataset.shapes)).max(axis=(0, 2)) if dataset.n_shapes else np.zeros(0)
    extent = float(np.ptp(dataset.neutral, axis=0).max())
    static = moved <= 1e-7 * max(extent, 1e-12)
    if static.all():
        warn(f"the dataset does not move these bundles: every one of its {dataset.n_shapes} shapes equals the "
             f"neutral at all {layout.n_bundles} bundles, so the index can only give the neutral face; "
             "check that the shapes are displacements on the neutral's topology")
    elif static.any():
        names = [layout.names[j] for j in np.flatnonzero(static)]
        warn(f"the dataset does not move these bundles ({len(names)} of {layout.n_bundles}): "
             f"{', '.join(names[:8])}{', ...' if len(names) > 8 else ''}; their markers can only give the neutral "
             "there: add shapes that move them, or move the bundles")
    return static


def write_frame_objs(folder, vertices, index, frames, prefix="frame") -> list[Path]:
    """One OBJ per listed frame, with the dataset's UVs (:func:`lgi_gpu.io.export.write_obj_sequence`)."""
    return write_obj_sequence(folder, vertices, index.faces, uv=index.uv, face_uv=index.face_uv, prefix=prefix,
                              frames=frames)
