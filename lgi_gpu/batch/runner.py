"""Batch solves on Ray: many takes in, one solved cache (result NPZ) per take out.

``lgi batch --index index.npz --out-dir solved/ 'takes/*.npz' takes/extra.csv``

* **Ray, not a scheduler of our own.** ``ray.init()`` starts a local Ray (``num_cpus``
  configurable) unless ``--address`` names an existing cluster. The index goes into the object
  store once (``ray.put`` of its arrays and its stitching state); every task gets a reference
  and each worker process keeps the index it last used, so the index is deserialised once per
  worker, not once per task. A task asks for ``num_gpus=1`` when the backend is warp-cuda.
* **"auto" is decided once for the cluster.** The backend by the cluster's GPUs; an index's
  weight method "auto" by one probe task with a task's resources, whose answer (a rasteriser or
  exact) every task then uses: decided per worker, two chunks of one take could re-weight
  differently and no longer equal the whole-take solve.
* **Who touches files.** On a cluster of other machines only the driver does: it reads each
  take, ships the markers through the object store and writes each output, so the workers need no
  shared file system (they need lgi_gpu installed). On a cluster of this machine alone (a local
  Ray) a take's task reads it, skips it when its output is finished, and writes the output beside
  its place, complete but not yet renamed; the driver then syncs it to disk and renames it into
  place (``lgi_gpu.io.atomic.publish_staged``) on a writer thread. The driver's one thread then only
  schedules, and no solve waits for the disk. (A take split into chunks is read by the driver,
  which checks the chunks against one another.)
* **Failures.** A take that cannot be read or whose solve raises is reported (take, error) and
  the others go on. A worker that dies (killed, out of memory, node lost) is a system failure:
  Ray re-runs its task (``max_retries``); an exception raised by the solve is not retried (it
  would raise again).
* **Reruns.** An output that exists, loads, has the take's frame count and carries the
  fingerprint of (index, markers, solve settings) is skipped; anything else is solved again.
  Outputs are written to a temporary file beside the target and renamed, so a crash never leaves
  a half-written output that a rerun would take for finished.

Chunks and the temporal criterion
---------------------------------
``choose_over_time`` is greedy with memory: bundle j's choice at frame t depends on the frame's
candidates and costs (which depend on frame t alone) and on the *state*
``prev[j]`` = j's choice at its last present frame before t (-1 before its first one). So a
solve started at any frame reproduces the whole-take choices from frame s on **if and only if its
state entering s equals the whole-take state entering s** -- everything after s is then the same
deterministic function of the same inputs. (Per bundle, two choice chains that once agree agree
for ever: they have re-synchronised.)

A take split into chunks of ``chunk_frames`` frames is solved as one task per chunk; the task for
the chunk starting at frame s also solves an *overlap* of frames [o, s) before it, discarded
afterwards, whose only purpose is to bring the state to where the whole-take solve has it:

1. **Overlap rule.** o is the latest frame such that every bundle has at least ``overlap``
   present samples in [o, s), or all of its present samples before s if it has fewer
   (:func:`overlap_start`). Counting present samples, not frames, keeps a marker occluded across
   the boundary from entering the chunk with no state at all. A bundle with all its history in
   the overlap starts exactly like the whole-take solve (from -1).
2. **Check.** The driver accepts chunks in order. Entering chunk c, it knows the exact state
   (from the accepted chunks before it: per bundle, the last chosen simplex). The task returns
   its own state at s (the last choice of each bundle within the overlap frames, i.e. the
   overlap's choices at each bundle's last present overlap frame). Equal: the chunk equals the
   whole-take solve, frame for frame and bit for bit (same stages on the same per-frame inputs).
3. **Extension.** Not equal: the chains had not re-synchronised within the overlap. The chunk is
   solved again with twice the overlap, and so on; at o = 0 the chunk's solve *is* the whole-take
   prefix, so the loop ends. Chunks after it need no redo: each is checked against the state of
   the accepted (corrected) chunks before it.

Hence chunked results equal the whole-take solve always, and the overlap only sets how often a
chunk is redone (the report counts these extensions). The default overlap of 16 present samples
is redone rarely at the default temporal weight (0.01: the chains re-synchronise within a few
frames); a large temporal weight makes the choice sticky and needs longer overlaps.
"""

from __future__ import annotations

import glob
import inspect
import os
import socket
import time
import weakref
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

import lgi_gpu
from lgi_gpu.capture.takes import MARKER_SUFFIXES, Take, read_mapping, read_take_for_index
from lgi_gpu.core.backends import BACKENDS
from lgi_gpu.core.index import LgiIndex
from lgi_gpu.core.model import SolveResult, fingerprint_arrays, missing_markers
from lgi_gpu.core.pipeline import BuildParams, SolveParams, solve
from lgi_gpu.io.atomic import atomic_open, publish_staged, remove_stale_temps, staged_open, temps_in_use
from lgi_gpu.io.npz import NPZ_READ_ERRORS, write_npz_stream
from lgi_gpu.stitching.nn_weights import NaturalNeighbourSession

__all__ = ["BatchSettings", "TakeOutcome", "BatchReport", "expand_takes", "output_paths", "overlap_start",
           "entry_state", "index_fingerprint", "solve_fingerprint", "finished_output",
           "save_batch_result", "cluster_backend", "read_batch_take", "run_batch", "settings_from_args",]

RESULT_KEYS = ("vertices", "simplex", "shape_ids", "weights", "inside", "residual", "present", "bundle_names",
               "shape_names")  # what `lgi solve` writes (lgi_gpu.cli.main.save_result)
FINGERPRINT_KEY = "batch_fingerprint"
TAKE_KEY = "take"
DEFAULT_OVERLAP = 16


@dataclass(frozen=True)
class BatchSettings:
    """How every take of a batch is solved.

    Attributes
    ----------
    method : {"fit", "paper"}
        The solve, as ``lgi solve --method`` (and its default, the neighbourhood fit, which filters
        each take whole: one task per take). The paper's solve can also be split into chunks.
    backend : str
        As for ``lgi solve`` (and its default); "warp-cuda" tasks ask Ray for ``gpus_per_task`` GPUs. "auto" is
        decided once for the cluster, not per worker: warp-cuda (tasks asking GPUs) where the Ray
        cluster has a GPU per task, else numpy (see :func:`run_batch`).
    temporal_weight : float
        :attr:`lgi_gpu.core.pipeline.SolveParams.temporal_weight` of the paper's solve (and its default).
    chunk_frames : int or None
        Frames per task (the paper's solve only); None (or 0): one task per take.
    overlap : int
        Present samples per bundle solved before each chunk (see the module docstring).
    max_retries : int
        Ray re-runs of a task whose worker died.
    gpus_per_task : float
        GPUs a warp-cuda task asks for.
    """

    method: str = SolveParams.method
    backend: str = inspect.signature(solve).parameters["backend"].default
    temporal_weight: float = SolveParams.temporal_weight
    chunk_frames: int | None = None
    overlap: int = DEFAULT_OVERLAP
    max_retries: int = 3
    gpus_per_task: float = 1.0

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.chunk_frames is not None and self.chunk_frames < 0:
            raise ValueError(f"chunk_frames must be positive (or 0/None: one task per take), got {self.chunk_frames}")
        if self.overlap < 1:
            raise ValueError(f"overlap must be at least 1 present sample, got {self.overlap}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if not (np.isfinite(self.gpus_per_task) and self.gpus_per_task > 0):
            raise ValueError(f"gpus_per_task must be > 0 (a fraction shares a GPU), got {self.gpus_per_task}")

        self.solve_params()  # its checks (the method, the temporal weight), before any task starts
        if self.method != "paper" and self.chunk_frames:
            raise ValueError(f"chunks (--chunk-frames) split the paper's solve only, whose chunks continue one another "
                             f"exactly; the {self.method} solve filters each take whole: leave chunks out or use the "
                             f"paper's solve (--method paper)")

    def solve_params(self) -> SolveParams:
        """The SolveParams every task solves with."""
        return SolveParams(method=self.method, temporal_weight=self.temporal_weight)

    @property
    def num_gpus(self) -> float:
        return self.gpus_per_task if self.backend == "warp-cuda" else 0.0


@dataclass
class TakeOutcome:
    """What happened to one take: status "solved", "skipped" (finished output found) or "failed"."""

    take: Path
    output: Path
    status: str
    error: str | None = None
    frames: int = 0
    seconds: float = 0.0
    chunks: int = 0
    extensions: int = 0  # chunks solved again with a longer overlap

    def line(self) -> str:
        if self.status == "failed":
            return f"{self.take}: failed: {self.error}"
        if self.status == "skipped":
            return f"{self.take}: skipped ({self.output} is finished)"
        extra = f", {self.chunks} chunks, {self.extensions} overlap extensions" if self.chunks > 1 else ""
        return f"{self.take}: solved {self.frames} frames in {self.seconds:.1f} s{extra} -> {self.output}"


@dataclass
class BatchReport:
    """What a batch did: one outcome per take, the wall time, and the backend and weight method
    the tasks used ("auto" resolved)."""

    outcomes: list[TakeOutcome] = field(default_factory=list)
    seconds: float = 0.0
    backend: str = ""
    weight_method: str = ""  # how the tasks re-weighted for missing markers (an index's "auto" resolved)

    def _with(self, status):
        return [o for o in self.outcomes if o.status == status]

    @property
    def solved(self) -> list[TakeOutcome]:
        return self._with("solved")

    @property
    def skipped(self) -> list[TakeOutcome]:
        return self._with("skipped")

    @property
    def failed(self) -> list[TakeOutcome]:
        return self._with("failed")

    def outcome(self, take) -> TakeOutcome:
        take = Path(take)
        return next(o for o in self.outcomes if o.take == take)

    def summary(self) -> str:
        frames = sum(o.frames for o in self.solved)
        rate = f" ({frames / self.seconds:.1f} frames/s)" if self.seconds > 0 and frames else ""
        how = f"; backend {self.backend}, {self.weight_method} weights" if self.backend and self.weight_method else ""
        return (f"{len(self.solved)} solved, {len(self.skipped)} skipped, {len(self.failed)} failed; "
                f"{frames} frames in {self.seconds:.1f} s{rate}{how}")


def _check_worker_imports() -> None:
    """Refuse a working directory whose ``lgi_gpu/`` is not the package running here.

    Ray puts the driver's working directory on every worker's ``sys.path``, ahead of the installed
    packages: started inside a source checkout with a regular install, the workers would import the
    checkout's ``lgi_gpu/``, where ``kernels/`` and ``fallback/`` are not mapped in, and every take would fail.
    """

    shadow = Path.cwd() / "lgi_gpu"
    if (shadow / "__init__.py").is_file() and shadow.resolve() != Path(lgi_gpu.__file__).resolve().parent:
        raise ValueError(f"the working directory {str(Path.cwd())!r} holds another lgi_gpu/ package, which Ray's workers "
                         "would import instead of the installed one: run the batch from another folder (or install "
                         "this checkout with pip install -e)")


def cluster_backend(settings: BatchSettings, cluster_gpus: float) -> BatchSettings:
    """``settings`` with backend "auto" decided for the whole cluster: warp-cuda where it has a GPU
    per task (the tasks then ask Ray for them), else numpy. Decided per worker instead, "auto"
    would run every task on a GPU Ray does not know is in use."""
    if settings.backend != "auto":
        return settings
    return replace(settings, backend="warp-cuda" if cluster_gpus >= settings.gpus_per_task > 0 else "numpy")


# ------------------------------------------------------------------------------------ takes and outputs

def expand_takes(specs) -> list[Path]:
    """Marker files from paths and glob patterns (``**`` recurses), in order, without duplicates.

    Raises ValueError for a pattern that matches nothing or a path that is not a file.
    """
    takes, seen = [], set()
    for spec in specs:
        spec = str(spec)
        if glob.has_magic(spec):
            matches = sorted(glob.glob(spec, recursive=True))
            matches = [m for m in matches if Path(m).suffix.lower() in MARKER_SUFFIXES and Path(m).is_file()]
            if not matches:
                raise ValueError(f"no marker file ({', '.join(MARKER_SUFFIXES)}) matches {spec!r}")
        else:
            if not Path(spec).is_file():
                raise ValueError(f"take {spec!r} is not a file")
            matches = [spec]
        for m in matches:
            key = os.path.abspath(m)
            if key not in seen:
                seen.add(key)
                takes.append(Path(m))
    return takes


def output_paths(takes, out_dir) -> list[Path]:
    """``out_dir/<take stem>.npz`` per take; two takes with one stem are refused (ValueError)."""
    out_dir = Path(out_dir)
    outputs = [out_dir / f"{Path(t).stem}.npz" for t in takes]
    by_output = {}
    for take, out in zip(takes, outputs):
        by_output.setdefault(out, []).append(str(take))
    clashes = {str(o): t for o, t in by_output.items() if len(t) > 1}
    if clashes:
        first = next(iter(clashes.items()))
        raise ValueError(f"{len(clashes)} outputs would be written by several takes, e.g. {first[0]} by {first[1]}; "
                         "rename the takes or batch them into different --out-dir folders")
    return outputs


def _check_cluster_address(address: str | None, timeout: float = 5.0) -> None:
    """ValueError unless something listens at a host:port (or ray://host:port) ``address``.

    Ray itself retries an address where nothing answers for many minutes, printing connection
    warnings, so a mistyped host or port would look like a hung batch. ``None`` and "auto" are
    Ray's to resolve (it fails at once when this machine runs no cluster).
    """

    if address is None or address in ("auto", "local"):
        return
    host, colon, port = address.split("://", 1)[-1].rpartition(":")
    if not colon or not host or not port.isdigit():
        raise ValueError(f"address {address!r}: expected host:port, ray://host:port or 'auto'")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ValueError(f"address {address!r}: no Ray cluster answers there ({exc.strerror or exc}); check the "
                         f"host and port, or start one with `ray start --head`") from None


def _check_out_dir(out_dir: Path) -> None:
    """Create ``out_dir`` (and its parents); ValueError naming it when it cannot hold outputs."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file in the way, or a parent we may not write
        raise ValueError(f"out_dir {out_dir}: cannot be created as a folder ({exc.strerror or exc})") from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise ValueError(f"out_dir {out_dir}: this user cannot write into it")


def index_fingerprint(index) -> str:
    """SHA-256 of every stored field of the index (what the solve reads); hashed once per index
    object (an index is not changed in place). Kept by the object itself, not with its derived
    arrays: ``dataclasses.replace`` hands those to a copy with other params."""
    if index not in _FINGERPRINTS:
        _FINGERPRINTS[index] = _index_fingerprint(index)
    return _FINGERPRINTS[index]


_FINGERPRINTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()   # index (by identity) -> its hash


def _index_fingerprint(index) -> str:
    arrays, extra = [], []
    for f in fields(index):
        if f.name.startswith("_"):
            continue
        value = getattr(index, f.name)
        if isinstance(value, np.ndarray):
            arrays.append(value)
        else:
            extra.append(f"{f.name}={value!r}")
    return fingerprint_arrays(*arrays, extra="|".join(extra))


def solve_fingerprint(index_print: str, markers: np.ndarray, settings: BatchSettings) -> str:
    """What an output is a function of: the index, the markers and the solve settings.

    Chunking, retries and GPUs per task are left out: they do not change the result.
    """

    # Every SolveParams field, defaults included: an output solved under other defaults is solved again.
    return fingerprint_arrays(np.asarray(markers, dtype=np.float64),
                              extra=f"{index_print}|{settings.solve_params()!r}|backend={settings.backend}")


def _npz_member_shape(archive: zipfile.ZipFile, key: str):
    with archive.open(key + ".npy") as member:
        version = np.lib.format.read_magic(member)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, _, _ = read_header(member)
    return shape


def finished_output(path, fingerprint: str, n_frames: int) -> bool:
    """Whether ``path`` is a complete output of this exact solve (a rerun may skip it).

    Reads the small members and the array headers only, not the meshes.
    """
    path = Path(path)
    if not path.is_file():
        return False
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if not all(k + ".npy" in names for k in RESULT_KEYS + (FINGERPRINT_KEY,)):
                return False
            with archive.open(FINGERPRINT_KEY + ".npy") as member:
                stored = str(np.lib.format.read_array(member, allow_pickle=False))
            if stored != fingerprint:
                return False
            return all(_npz_member_shape(archive, k)[:1] == (n_frames,)
                       for k in ("vertices", "simplex", "weights", "present"))
    except (*NPZ_READ_ERRORS, ValueError):
        return False


def _output_arrays(result, index, fingerprint: str, take: str) -> dict:
    arrays = result.file_arrays(index.bundle_names, index.shape_names)
    arrays[FINGERPRINT_KEY] = np.array(fingerprint)
    arrays[TAKE_KEY] = np.array(str(take))
    return arrays


def save_batch_result(path, result, index, fingerprint: str, take: str = "", sync: bool = True) -> Path:
    """The arrays ``lgi solve`` writes, plus the fingerprint and the take; atomic (temp file + rename),
    synced to disk first unless ``sync`` is False (:func:`lgi_gpu.io.atomic.atomic_open`)."""
    path = Path(path)
    with atomic_open(path, sync=sync) as stream:
        write_npz_stream(stream, _output_arrays(result, index, fingerprint, take))
    return path


def stage_batch_result(path, result, index, fingerprint: str, take: str = "") -> str:
    """:func:`save_batch_result`'s file, written complete beside ``path`` and left there (the
    temporary's path is returned) for :func:`lgi_gpu.io.atomic.publish_staged` to sync and rename."""
    with staged_open(Path(path)) as (stream, temp):
        write_npz_stream(stream, _output_arrays(result, index, fingerprint, take))
    return temp


# ------------------------------------------------------------------------------- the chunk/overlap rule

def overlap_start(present: np.ndarray, start: int, overlap: int) -> int:
    """First frame of the overlap solved before a chunk starting at ``start``.

    The latest frame o such that every bundle has ``overlap`` present samples in [o, start), or all
    of its present samples before ``start`` when it has fewer. 0 for ``start`` = 0.

    Parameters
    ----------
    present : (F, J) bool array
    start : int
    overlap : int
    """
    if start <= 0:
        return 0
    before = present[:start]
    counts = before.sum(axis=0)
    o = start
    for j in np.flatnonzero(counts):
        frames = np.flatnonzero(before[:, j])
        o = min(o, int(frames[-min(overlap, frames.size)]))
    return o


def entry_state(simplex: np.ndarray, initial: np.ndarray | None = None) -> np.ndarray:
    """Each bundle's last chosen simplex over the frames of ``simplex`` (F, J), -1 where missing.

    This is the state ``choose_over_time`` carries into the next frame; ``initial`` is the state
    before these frames (default: none, -1).
    """
    state = np.full(simplex.shape[1], -1, dtype=np.int64) if initial is None else np.array(initial, dtype=np.int64)
    if simplex.shape[0] == 0:
        return state
    seen = simplex >= 0
    last = simplex.shape[0] - 1 - np.argmax(seen[::-1], axis=0)
    has = seen.any(axis=0)
    state[has] = simplex[last[has], np.flatnonzero(has)]
    return state


# ------------------------------------------------------------------------------------------ Ray tasks

_WORKER_INDEX: dict = {}  # per worker process: the index last fetched, by the fingerprint of what was put


def _index_payload(index) -> dict:
    payload = {f.name: getattr(index, f.name) for f in fields(index) if not f.name.startswith("_")}
    payload["_stitching"] = index.stitching()
    return payload


def _worker_index(box):
    """The LgiIndex of ``box`` = (key, [object ref], weight method or None), fetched once per worker
    process; a weight method given replaces the index's own (its "auto", resolved for the cluster).

    ``key`` names what was put in the object store, so the probe that resolves "auto" and the tasks
    after it share one fetch: the resolved method only makes a shallow copy with other params.
    """
    import ray  # heavy, imported on use: loads Ray


    key, (ref,), weight_method = box
    if key not in _WORKER_INDEX:
        payload = dict(ray.get(ref))
        stitching = payload.pop("_stitching")
        index = LgiIndex(**payload)
        index._derived["stitching"] = stitching
        _WORKER_INDEX.clear()  # one index per worker: a new batch's index replaces the old one
        _WORKER_INDEX[key] = index
    index = _WORKER_INDEX[key]
    if weight_method is None or index.params.get("weight_method") == weight_method:
        return index
    if (key, weight_method) not in _WORKER_INDEX:  # kept, so what its solves derive is derived once
        resolved = replace(index, params={**index.params, "weight_method": weight_method})
        resolved._derived.update(index._derived)  # the same arrays, so the same derived ones
        _WORKER_INDEX[key, weight_method] = resolved
    return _WORKER_INDEX[key, weight_method]


def _resolve_weight_method(index_box) -> tuple[str, str]:
    """What the index's weight method "auto" is on this worker: (method, device or fallback reasons)."""

    index = _worker_index(index_box)
    session = NaturalNeighbourSession(index.stitching(), method="auto",
                                      resolution=int(index.params.get("weight_resolution",
                                                                      BuildParams.weight_resolution)))
    try:
        why = "; ".join(f"{m}: {reason}" for m, reason in session.fallbacks.items())
        return session.method, session.device if session.raster is not None else why
    finally:
        session.close()


def _solve_chunk(index_box, markers, lead_start: int, start: int, stop: int, backend: str, params: SolveParams,
                 fps: float, solve_fn):
    """Solve frames [lead_start, stop); return (state entering ``start``, result of [start, stop)).
    Chunks are the paper's solve's, which continue one another exactly through the entry state; the
    driver checks them against one another and writes the take."""

    index = _worker_index(index_box)
    window = np.array(markers[lead_start:stop], dtype=np.float64)  # a writable copy of the window
    result = (solve_fn or solve)(index, window, backend=backend, params=params, fps=fps)
    lead = start - lead_start
    state = entry_state(result.simplex[:lead])
    return state, SolveResult(**{f.name: _frames_of(getattr(result, f.name), slice(lead, None))
                                 for f in fields(result)})


def _read_for_output(index, path, output, read_options: dict, settings: BatchSettings, index_print: str,
                     force: bool) -> tuple[Take, str, bool]:
    """A take as the batch reads it (:func:`read_batch_take`), its solve's fingerprint, and whether
    ``output`` is already that solve's finished output (never with ``force``): the driver's check of a
    take and a file task's alike."""
    read = read_batch_take(index, path, **read_options)
    fingerprint = solve_fingerprint(index_print, read.markers, settings)
    return read, fingerprint, not force and finished_output(output, fingerprint, read.markers.shape[0])


def _solve_take_file(index_box, path: str, output: str, read_options: dict, settings: BatchSettings, index_print: str,
                     force: bool, solve_fn, take_name: str):
    """A whole take on a worker that sees the driver's files: read, skipped when ``output`` is a
    finished one (:func:`finished_output`), else solved and its output staged beside ``output``
    (:func:`stage_batch_result`) for the driver to publish. Returns (status, frames, the staged
    file or None): ("skipped", F, None) or ("solved", F, temp). The driver then only schedules: a
    take's reading, hashing and markers cross no driver thread and no object store. ``path`` and
    ``output`` are absolute (a worker's working folder need not be the driver's); ``take_name`` is
    the take as it was given, which the output records."""

    index = _worker_index(index_box)
    read, fingerprint, finished = _read_for_output(index, path, output, read_options, settings, index_print, force)
    markers = read.markers
    if finished:
        return "skipped", markers.shape[0], None
    result = (solve_fn or solve)(index, markers, backend=settings.backend, params=settings.solve_params(),
                                 fps=read.fps)
    try:
        temp = stage_batch_result(output, result, index, fingerprint, take_name)
    except Exception as exc:   # the take fails with what the driver's writer would have said
        raise OutputWriteError(f"writing {output}: {_error_text(exc)}") from None
    return "solved", markers.shape[0], temp


@dataclass
class _FileTask:
    """A whole take in flight as one task that reads and stages it (:func:`_solve_take_file`)."""

    number: int
    path: Path
    output: Path
    started: float = field(default_factory=time.perf_counter)
    frames: int = 0


class OutputWriteError(RuntimeError):
    """A task solved its take but could not write the output."""


def _concatenate(parts):
    """One result of a take's chunks, in order (a take of one chunk is its result as it came, not a
    copy: a 300-frame take's meshes are 34 MB, copied in the driver's one thread)."""
    if len(parts) == 1:
        return parts[0]
    return SolveResult(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                          if isinstance(getattr(parts[0], f.name), np.ndarray) else getattr(parts[0], f.name)
                          for f in fields(parts[0])})


def _frames_of(value, frames: slice):
    """A result field's frames (per-frame arrays), or the field itself (method, noise)."""
    return np.ascontiguousarray(value[frames]) if isinstance(value, np.ndarray) else value


class BatchError(RuntimeError):
    """The batch as a whole cannot run (not one take's failure, which its outcome reports)."""


def _error_text(exc: BaseException) -> str:
    import ray  # heavy, imported on use: loads Ray

    cause = exc
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = exc.cause if getattr(exc, "cause", None) is not None else exc
        if isinstance(cause, ray.exceptions.RayTaskError):  # no cause kept: first line of the remote error
            return str(cause).strip().splitlines()[-1]
    text = str(cause).strip().splitlines()
    if isinstance(cause, OutputWriteError):   # already says what failed: "writing <path>: <error>"
        return text[0]
    return f"{type(cause).__name__}: {text[0] if text else ''}".rstrip(": ")


def _duration(seconds: float) -> str:
    """A rough duration for a log line: 42 s, 7 min, 3.5 h."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _stall_line(ray, stall_seconds: float, n_pending: int) -> str:
    return (f"waiting: no task has finished for {stall_seconds:.0f} s; {n_pending} pending, free resources "
            f"{ray.available_resources()} (Ray's logs: /tmp/ray/session_latest/logs)")


class _Take:
    """One take in flight: its chunks, the accepted prefix and the running state."""

    def __init__(self, number, path, output, markers, fingerprint, chunk_frames, fps: float):
        self.number, self.path, self.output = number, path, output
        self.markers, self.fingerprint, self.fps = markers, fingerprint, fps
        self.present = ~missing_markers(markers)
        n = markers.shape[0]
        size = n if not chunk_frames else chunk_frames
        self.bounds = [(s, min(s + size, n)) for s in range(0, n, size)]
        self.results = [None] * len(self.bounds)  # (state, result) as returned, per chunk
        self.overlaps = [0] * len(self.bounds)  # present samples per bundle asked for, per chunk
        self.accepted = 0
        self.state = np.full(markers.shape[1], -1, dtype=np.int64)
        self.parts = []
        self.extensions = 0
        self.started = time.perf_counter()
        self.markers_ref = None


def read_batch_take(index, path, *, mapping=None, units: str | None = None) -> Take:
    """A take as every batch task solves it: its (F, J, 3) markers in the index's bundle order and
    its frame rate (the fit's temporal filter runs on the take's clock).

    Read by :func:`lgi_gpu.capture.takes.read_take_for_index`, the reader of ``lgi solve`` (which may
    then stabilise or fill gaps, on request): the same formats, units, label mapping and refusals, and
    the markers off the marker region on the skin under them.
    """
    return read_take_for_index(index, path, mapping=mapping, units=units)


def _init_ray(ray, address: str | None, num_cpus: int | None, num_gpus: int | None) -> bool:
    """Connect to the cluster at ``address`` or start a local Ray, unless Ray is running in this
    process already; whether it was started here (and so is shut down at the end)."""
    if ray.is_initialized():
        return False
    if address is not None and (num_cpus is not None or num_gpus is not None):
        raise ValueError("num_cpus/num_gpus configure a local Ray; a cluster at --address has its own")
    if num_cpus is not None and num_cpus < 1:  # Ray would abort in C++ with no message
        raise ValueError(f"num_cpus must be at least 1 (a task needs a CPU), got {num_cpus}")
    if num_gpus is not None and num_gpus < 0:
        raise ValueError(f"num_gpus must be >= 0, got {num_gpus}")
    _check_cluster_address(address)
    # "local": always a new local Ray, never a cluster that happens to run on this machine.
    try:
        ray.init(address=address or "local", num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False,
                 logging_level="WARNING")
    except ConnectionError as exc:  # "auto" where this machine runs no cluster, or one that went away
        raise ValueError(f"address {address!r}: {exc}") from None
    return True


def _settle_backend(ray, settings: BatchSettings, log) -> BatchSettings:
    """``settings`` with backend "auto" decided for the cluster; refused when its tasks could never
    get the GPUs they ask for."""
    gpus = ray.cluster_resources().get("GPU", 0)
    if settings.backend == "auto":
        settings = cluster_backend(settings, gpus)
        log(f"backend auto: {settings.backend} (the Ray cluster has {gpus:g} GPU{'s' if gpus != 1 else ''})")
    if settings.num_gpus > 0 and gpus < settings.num_gpus:
        raise ValueError(f"backend {settings.backend} asks {settings.num_gpus:g} GPU per task but the Ray cluster "
                         f"has {gpus:g}: its tasks could never run")
    return settings


def _put_index(ray, index, settings: BatchSettings, log, stall_seconds: float):
    """Put the index into the object store once; decide its weight method "auto" for every task.

    Returns
    -------
    box : tuple
        What each task gets (see :func:`_worker_index`).
    index_print : str
        The index's part of every output's fingerprint (with the weight method "auto" resolved to).
    weight_method : str
        How the tasks re-weight for missing markers.
    """
    index_print = index_fingerprint(index)
    box = (index_print, [ray.put(_index_payload(index))], None)
    weight_method = index.params.get("weight_method", BuildParams.weight_method)
    if weight_method != "auto":
        return box, index_print, weight_method
    # Decided once, on a worker with a task's resources: per worker, one take (or one chunk of a take)
    # could be rasterised and the next exact. A worker that cannot then run the method fails its take
    # with the reason instead of stitching differently.
    probe = ray.remote(_resolve_weight_method).options(num_cpus=1, num_gpus=settings.num_gpus,
                                                       max_retries=settings.max_retries)
    ref = probe.remote(box)
    while not ray.wait([ref], timeout=stall_seconds)[0]:  # a worker that cannot start: say so
        log(_stall_line(ray, stall_seconds, 1))
    try:
        weight_method, found = ray.get(ref)
    except ray.exceptions.RayError as exc:  # every take would need the answer: stop, with the reason
        raise BatchError(f"weights auto: the probe task that decides the weight method for every take "
                         f"failed ({_error_text(exc)}); no take was started. Fix the workers, or rebuild "
                         f"the index with `lgi build --weights exact` (or opencl, moderngl)") from None
    log(f"weights auto: {weight_method} on every task ({found})")
    # The same fetch; outputs get the method.
    return (box[0], box[1], weight_method), f"{index_print}|weights={weight_method}", weight_method


def _cluster_is_this_machine(ray) -> bool:
    """Whether every live node of the cluster is the driver's machine (a local Ray, or one at an
    address on it), so that a task's worker can write where the driver would."""
    here = ray.util.get_node_ip_address()
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return bool(nodes) and all(n.get("NodeManagerAddress") == here for n in nodes)


class _BatchRun:
    """The driver's loop over a batch's takes: read each take, submit its chunks as Ray tasks, accept
    the chunks in order (redoing one whose entry state differs), and write each finished take's output
    on a writer thread. On a cluster of this machine alone an unchunked take is one task that reads it
    and stages its output, which a writer thread publishes.

    Parameters
    ----------
    ray : module
    index : LgiIndex
    box : tuple
        The index in the object store (:func:`_put_index`).
    index_print : str
    settings : BatchSettings
        With the backend decided (:func:`_settle_backend`).
    force : bool
    solve_fn : callable or None
    log : callable
    start_time : float
        ``time.perf_counter()`` when the batch started: the time-left estimate counts from it.
    n_takes : int
    read_options : dict
        ``mapping`` and ``units`` for :func:`read_batch_take`.
    sync_outputs : bool
        As :func:`run_batch`'s.
    """

    def __init__(self, ray, index, box, index_print: str, settings: BatchSettings, *, force: bool, solve_fn, log,
                 start_time: float, n_takes: int, read_options: dict, sync_outputs: bool = True):
        self.ray, self.index, self.box, self.index_print, self.settings = ray, index, box, index_print, settings
        self.force, self.solve_fn, self.log = force, solve_fn, log
        self.start_time, self.n_takes, self.read_options = start_time, n_takes, read_options
        self.sync_outputs = sync_outputs
        self.remote = ray.remote(_solve_chunk).options(num_cpus=1, num_gpus=settings.num_gpus,
                                                       max_retries=settings.max_retries, retry_exceptions=False)
        self.pending = {}  # object ref -> (take, chunk number), or (_FileTask, None)
        self.writes = {}  # future -> take or _FileTask
        # Workers that see the driver's files read unchunked takes and stage their outputs, which the
        # driver publishes.
        self.workers_read = not settings.chunk_frames and _cluster_is_this_machine(ray)
        self.remote_file = ray.remote(_solve_take_file).options(num_cpus=1, num_gpus=settings.num_gpus,
                                                                max_retries=settings.max_retries,
                                                                retry_exceptions=False)
        self.outcomes = {}  # take number -> TakeOutcome
        self.failed_takes = set()
        self.pool = None  # the writer threads, while solve_all runs
        self.abandoned = []  # outputs of file tasks still in flight when the batch stopped

    def solve_all(self, takes, outputs, *, max_pending_tasks: int, writers: int, stall_seconds: float) -> list:
        """Solve every take; its outcomes, in the order of ``takes``."""
        waiting = list(enumerate(zip(takes, outputs)))[::-1]  # a stack: takes not yet read
        # The publishing in flight finishes on the way out (the pool's exit waits for it), also when
        # interrupted; what the tasks still in flight stage is removed instead.
        with ThreadPoolExecutor(max_workers=max(1, writers)) as self.pool:
            try:
                self.loop(waiting, max_pending_tasks, stall_seconds)
            except BaseException:
                self.abandon_staged()
                raise
        return [self.outcomes[n] for n in sorted(self.outcomes)]

    def loop(self, waiting: list, max_pending_tasks: int, stall_seconds: float) -> None:
        last_progress = time.perf_counter()
        while waiting or self.pending or self.writes:
            while waiting and len(self.pending) < max_pending_tasks:
                number, (path, output) = waiting.pop()
                if self.workers_read:
                    self.submit_file(_FileTask(number, path, output))
                else:
                    self.read(number, path, output)
            self.collect_writes()
            if not self.pending:
                if self.writes:
                    time.sleep(0.01)
                continue
            done, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=0.2)
            if done:
                last_progress = time.perf_counter()
            elif time.perf_counter() - last_progress > stall_seconds:
                last_progress = time.perf_counter()
                self.log(_stall_line(self.ray, stall_seconds, len(self.pending)))
            self.collect_results(done)

    def abandon_staged(self) -> None:
        """A batch stopped with file tasks in flight: the file a finished one staged is removed now;
        a running one is cancelled (its worker stops), and its outputs' temporaries are removed once
        their workers are gone (:meth:`remove_abandoned`)."""
        for ref, (task, _) in list(self.pending.items()):
            if not isinstance(task, _FileTask):
                continue
            self.abandoned.append(task.output)
            try:
                if self.ray.wait([ref], timeout=0)[0]:
                    temp = self.ray.get(ref)[2]
                    if temp:
                        Path(temp).unlink(missing_ok=True)
                else:
                    self.ray.cancel(ref, force=True)
            except Exception:   # the task failed, or Ray is going down: its worker's temporary is stale
                continue

    def remove_abandoned(self, wait_seconds: float = 5.0) -> None:
        """Remove the temporaries of abandoned outputs whose workers have stopped (waiting for them
        a few seconds: a cancelled or shut down worker exits soon after)."""
        deadline = time.perf_counter() + wait_seconds
        while self.abandoned:
            for output in self.abandoned:
                remove_stale_temps(output)
            self.abandoned = [o for o in self.abandoned if temps_in_use(o)]
            if not self.abandoned or time.perf_counter() > deadline:
                return
            time.sleep(0.1)

    def record(self, number: int, outcome: TakeOutcome) -> None:
        """Keep a take's outcome; log it with the count done and, once takes have run, the time left."""
        self.outcomes[number] = outcome
        ran = sum(o.status != "skipped" for o in self.outcomes.values())
        left = self.n_takes - len(self.outcomes)
        eta = ""
        if ran and left:  # throughput so far over the takes that ran (skipped ones cost nothing)
            eta = f", ~{_duration(left * (time.perf_counter() - self.start_time) / ran)} left"
        self.log(f"[{len(self.outcomes)}/{self.n_takes}{eta}] {outcome.line()}")

    def finish(self, take: _Take, status: str, error: str | None = None) -> None:
        outcome = TakeOutcome(take=take.path, output=take.output, status=status, error=error,
                              frames=take.markers.shape[0], chunks=len(take.bounds),
                              extensions=take.extensions, seconds=time.perf_counter() - take.started)
        self.record(take.number, outcome)

    def read(self, number: int, path: Path, output: Path) -> None:
        """Read a take; skip it when its output is finished, else submit every chunk."""
        try:
            read, fingerprint, finished = _read_for_output(self.index, path, output, self.read_options, self.settings,
                                                           self.index_print, self.force)
        except Exception as exc:  # an unreadable or mismatched take: report it, go on
            self.record(number, TakeOutcome(take=path, output=output, status="failed", error=_error_text(exc)))
            return
        markers = read.markers
        take = _Take(number, path, output, markers, fingerprint, self.settings.chunk_frames, read.fps)
        if finished:
            self.finish(take, "skipped")
            return
        take.markers_ref = self.ray.put(markers)
        take.overlaps = [self.settings.overlap] * len(take.bounds)
        for c in range(len(take.bounds)):
            self.submit(take, c)

    def submit_file(self, task: _FileTask) -> None:
        """A whole take as one task that reads, solves and stages it (:func:`_solve_take_file`)."""
        ref = self.remote_file.remote(self.box, os.path.abspath(task.path), os.path.abspath(task.output),
                                      self.read_options, self.settings, self.index_print, self.force, self.solve_fn,
                                      str(task.path))
        self.pending[ref] = (task, None)

    def file_outcome(self, task: _FileTask, status: str, error: str | None = None) -> None:
        self.record(task.number, TakeOutcome(take=task.path, output=task.output, status=status, error=error,
                                             frames=task.frames, chunks=1 if task.frames else 0,
                                             seconds=time.perf_counter() - task.started))

    def collect_file(self, ref, task: _FileTask) -> None:
        """A file task's answer: skipped, or staged (published on a writer thread), or failed."""
        try:
            status, task.frames, temp = self.ray.get(ref)
        except Exception as exc:   # the take could not be read, its solve raised, or its worker died
            self.file_outcome(task, "failed", _error_text(exc))
            return
        if status == "skipped":
            self.file_outcome(task, "skipped")
        else:
            self.writes[self.pool.submit(publish_staged, temp, task.output, self.sync_outputs)] = task

    def submit(self, take: _Take, chunk: int) -> None:
        start, stop = take.bounds[chunk]
        lead_start = overlap_start(take.present, start, take.overlaps[chunk])
        ref = self.remote.remote(self.box, take.markers_ref, lead_start, start, stop, self.settings.backend,
                                 self.settings.solve_params(), take.fps, self.solve_fn)
        self.pending[ref] = (take, chunk)

    def advance(self, take: _Take) -> None:
        """Accept the chunks that are in, in order; redo a chunk whose state differs."""
        while take.accepted < len(take.bounds) and take.results[take.accepted] is not None:
            c = take.accepted
            state, part = take.results[c]
            if c > 0 and not np.array_equal(state, take.state):
                start = take.bounds[c][0]
                if overlap_start(take.present, start, take.overlaps[c]) == 0:
                    raise RuntimeError(f"chunk at frame {start} differs from the whole-take solve although "
                                       "its overlap reaches frame 0: the solve is not deterministic")
                take.results[c] = None
                take.overlaps[c] *= 2
                take.extensions += 1
                self.submit(take, c)
                return
            take.state = entry_state(part.simplex, take.state)
            take.parts.append(part)
            take.results[c] = None
            take.accepted += 1
        if take.accepted == len(take.bounds):
            result = _concatenate(take.parts)
            take.parts = []
            take.markers_ref = None
            self.writes[self.pool.submit(save_batch_result, take.output, result, self.index, take.fingerprint,
                                         str(take.path), self.sync_outputs)] = take

    def collect_writes(self) -> None:
        """Outcomes of the outputs written since the last call."""
        for future in [f for f in self.writes if f.done()]:
            take = self.writes.pop(future)
            finish = self.file_outcome if isinstance(take, _FileTask) else self.finish
            try:
                future.result()
                finish(take, "solved")
            except Exception as exc:
                finish(take, "failed", f"writing {take.output}: {_error_text(exc)}")

    def collect_results(self, done) -> None:
        """Take in the finished tasks ``done``; a task that raised fails its take."""
        for ref in done:
            take, chunk = self.pending.pop(ref)
            if isinstance(take, _FileTask):
                self.collect_file(ref, take)
                continue
            if take.number in self.failed_takes:
                continue
            try:
                take.results[chunk] = self.ray.get(ref)
                self.advance(take)
            except Exception as exc:  # the solve raised, or its worker died past max_retries
                # Its other chunks still run; their results are dropped when they come in.
                self.failed_takes.add(take.number)
                take.results, take.parts, take.markers_ref = [None] * len(take.bounds), [], None
                self.finish(take, "failed", _error_text(exc))


def run_batch(index, takes, out_dir, *, settings: BatchSettings | None = None, address: str | None = None,
              num_cpus: int | None = None, num_gpus: int | None = None, force: bool = False,
              max_pending_tasks: int | None = None, writers: int = 4, log=print, solve_fn=None,
              stall_seconds: float = 300.0, mapping=None, units: str | None = None,
              sync_outputs: bool = True) -> BatchReport:
    """Solve every take on Ray and write one output per take into ``out_dir``.

    Parameters
    ----------
    index : LgiIndex
    takes : sequence of paths
        Marker files (.c3d, .trc, .csv or .npz; see :func:`expand_takes` for globs), read as
        ``lgi solve`` reads them (:func:`read_batch_take`).
    out_dir : path
        Outputs ``<take stem>.npz``, in the format of ``lgi solve`` plus ``batch_fingerprint`` and
        ``take``.
    settings : BatchSettings
    address : str, optional
        An existing Ray cluster ("auto": the one running on this machine, or "ray://host:10001");
        default: a new local Ray started here (and shut down at the end).
        When Ray is already initialised in this process it is used as it is.
    num_cpus, num_gpus : int, optional
        Resources of the local Ray started here.
    force : bool
        Solve again even where a finished output exists.
    max_pending_tasks : int, optional
        Tasks submitted and not yet collected (Ray's usual back-pressure); default 2 per CPU.
    writers : int
        The driver's threads that write outputs (see lgi_gpu.io.npz) while the solves go on, or on a
        cluster of this machine publish the outputs the tasks staged (each a sync to disk: a wait,
        not CPU work).
    log : callable or None
        Receives one line per take.
    solve_fn : callable, optional
        Replaces ``lgi_gpu.core.pipeline.solve`` inside the tasks (same signature); for instrumentation
        and fault-injection tests.
    stall_seconds : float
        When no task has finished for this long, ``log`` gets a line with the tasks pending and the
        cluster's free resources (again every ``stall_seconds``): a cluster whose workers cannot
        start, or whose free resources fit no task, otherwise waits without a word.
    mapping : dict, str or path-like, optional
        Every take's label mapping (:func:`lgi_gpu.capture.takes.read_take`).
    units : {"mm", "cm", "m"}, optional
        Every take's units; default: what each file states, else the dataset's.
    sync_outputs : bool
        Sync each output to disk before it is renamed into place and reported solved. False renames
        it as soon as it is complete: whole after any process's crash, but a power loss may lose the
        latest outputs (or leave them empty), which a rerun then solves again. Where the disk's synced
        writes (a 300-frame take's output is 37 MB on the ICT face) are slower than the solves, this
        sets the batch's rate.

    Returns
    -------
    BatchReport
    """
    import ray  # heavy, imported on use: loads Ray

    settings = settings or BatchSettings()
    log = log or (lambda line: None)
    _check_worker_imports()
    takes = [Path(t) for t in takes]
    outputs = output_paths(takes, out_dir)
    _check_out_dir(Path(out_dir))  # before any solve: a folder that cannot take outputs fails every take
    if mapping is not None and not isinstance(mapping, dict):
        mapping = read_mapping(mapping)  # read once, and refused before Ray starts
    started_here = _init_ray(ray, address, num_cpus, num_gpus)
    start_time = time.perf_counter()
    report = BatchReport()
    run = None
    try:
        settings = _settle_backend(ray, settings, log)
        report.backend = settings.backend
        if max_pending_tasks is None:
            max_pending_tasks = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        box, index_print, report.weight_method = _put_index(ray, index, settings, log, stall_seconds)
        run = _BatchRun(ray, index, box, index_print, settings, force=force, solve_fn=solve_fn, log=log,
                        start_time=start_time, n_takes=len(takes),
                        read_options={"mapping": mapping, "units": units}, sync_outputs=sync_outputs)
        report.outcomes = run.solve_all(takes, outputs, max_pending_tasks=max_pending_tasks, writers=writers,
                                        stall_seconds=stall_seconds)
    finally:
        report.seconds = time.perf_counter() - start_time
        if started_here:
            ray.shutdown()
        if run is not None:
            run.remove_abandoned()
    return report


# ------------------------------------------------------------------------------------------------ CLI

def settings_from_args(args) -> BatchSettings:
    """BatchSettings from ``lgi batch``'s options."""
    return BatchSettings(method=args.method, backend=args.backend, temporal_weight=args.temporal_weight,
                         chunk_frames=args.chunk_frames or None, overlap=args.overlap,
                         max_retries=args.max_retries, gpus_per_task=args.gpus_per_task)
