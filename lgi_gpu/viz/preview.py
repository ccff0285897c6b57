"""``lgi preview``: an interactive preview of a take in the browser, served on 127.0.0.1 only.

The page (``lgi_gpu/viz/static/preview.html`` and ``preview.js``: plain JavaScript and WebGL2,
nothing fetched from outside) plays and scrubs the take, orbits the camera, switches between LGI,
the baselines and ground truth, shows the markers and error heatmaps, and lets the user drag a
marker: the server re-solves that frame with the moved markers (``pipeline.solve(index, markers,
backend="auto")`` for LGI, the same baseline object for a baseline) and the face follows.

Endpoints (all on the loopback interface):

=======================  ======  ==========================================================
``/``                    GET     the page
``/api/meta``            GET     JSON: sizes, fps, camera, methods and their status
``/api/triangles``       GET     uint32 (T * 3) triangle vertex ids
``/api/markers``         GET     float32 (F * J * 3) markers, NaN where missing
``/api/frames``          GET     float32 (count * V * 3) vertices: ``?method=&start=&count=``
``/api/solve``           POST    JSON ``{frame, method, markers: [[x, y, z] | null, ...]}`` ->
                                 float32 (V * 3) vertices, header ``X-Solve-Seconds``
``/api/shutdown``        POST    stops the server
=======================  ======  ==========================================================

The server is bounded: it stops on ``/api/shutdown``, on Ctrl-C, or after ``max_idle`` seconds
without a request; request bodies are capped; the methods are solved once, in one background thread.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlparse

import numpy as np

from lgi_gpu.capture.takes import read_take_for_index
from lgi_gpu.core.index import load_index
from lgi_gpu.core.model import missing_markers
from lgi_gpu.core.pipeline import SolveParams, build_index, prepare_frame_solves, solve, validate_markers
from lgi_gpu.datasets.ict import default_dataset
from lgi_gpu.datasets.layouts import default_layout
from lgi_gpu.viz import methods as m
from lgi_gpu.viz.render import Camera, read_result, read_truth

__all__ = ["PreviewSession", "PreviewServer",]

LOOPBACK = ("127.0.0.1", "localhost", "::1")
MAX_BODY = 4 * 1024 * 1024  # bytes of a POST body
MAX_FRAMES_PER_REQUEST = 256
# An edited frame's markers are where the user put them, not measurements: exact, so the surface
# passes through each (the take itself is solved with its noise).
EDIT_PARAMS = SolveParams(noise_mm=(0.0, 0.0))
STATIC = {"/": ("preview.html", "text/html; charset=utf-8"),
          "/preview.html": ("preview.html", "text/html; charset=utf-8"),
          "/preview.js": ("preview.js", "text/javascript; charset=utf-8")}


class PreviewSession:
    """What the page shows: an index, a take's markers, and each method's reconstruction.

    Parameters
    ----------
    index : LgiIndex
    markers : (F, J, 3) float array, NaN where missing
    truth : (F, V, 3) float array, optional
    name : str
        The take's name, shown in the page.
    fps : float
    first_frame : int
        Frame number of the take's first frame (labels only).
    methods : sequence of str
        Which of :data:`lgi_gpu.viz.methods.METHODS` to solve (in a background thread; see :meth:`start`).
    solved : dict, optional
        Method key to (F, V, 3) vertices already solved (e.g. a result file's LGI), not solved again.
    params : dict, optional
        Baseline parameters (default :data:`lgi_gpu.viz.methods.TUNED`).
    backend : str
        LGI backend for the take and for re-solves ("auto": the best available).
    """

    def __init__(self, index, markers, *, truth=None, name: str = "take", fps: float = 30.0, first_frame: int = 0,
                 methods=m.METHODS, solved: dict | None = None, params: dict | None = None,
                 backend: str = "auto") -> None:
        self.index = index
        self.markers = validate_markers(markers, index.n_bundles).astype(np.float32)
        self.n_frames = self.markers.shape[0]
        if truth is not None:
            truth = np.asarray(truth, dtype=np.float32)
            if truth.shape != (self.n_frames, index.n_vertices, 3):
                raise ValueError(f"truth must be ({self.n_frames}, {index.n_vertices}, 3), got {truth.shape}")
        self.name, self.fps, self.first_frame = str(name), float(fps), int(first_frame)
        self.backend = backend
        self.params = {**m.TUNED, **(params or {})}
        self.region = int(index.marker_region)
        self.triangles = np.ascontiguousarray(index.triangles, dtype=np.uint32)
        self._baselines = m.make_baselines(index, self.params, methods)
        keys = [k for k in m.METHODS if k in methods and (k == "lgi" or k in self._baselines)]
        self.vertices: dict[str, np.ndarray] = {}
        self.status: dict[str, str] = {k: "pending" for k in keys}
        self.seconds: dict[str, float] = {}
        for key, verts in (solved or {}).items():
            verts = np.ascontiguousarray(verts, dtype=np.float32)
            if verts.shape != (self.n_frames, index.n_vertices, 3):
                raise ValueError(f"solved[{key!r}] must be ({self.n_frames}, {index.n_vertices}, 3), got {verts.shape}")
            self.vertices[key] = verts
            self.status[key] = "ready"
        if truth is not None:
            self.vertices["truth"] = np.ascontiguousarray(truth)
            self.status["truth"] = "ready"
        # One LGI solve at a time (the index caches derived state); each baseline has its own lock, so
        # a re-solve never waits for the slow background fit of another method.
        self._locks = {key: threading.Lock() for key in ["lgi", *self._baselines]}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.errors: dict[str, str] = {}
        neutral = np.asarray(index.neutral, np.float64)
        points = neutral[: self.region]

        camera = Camera.framing(points, aspect=1.25, margin=1.2)
        self.camera = {"target": [float(x) for x in camera.target], "distance": float(camera.distance)}
        self.vmax_mm = 2.0

    # -------------------------------------------------------------- solving the take
    def start(self) -> None:
        """Solve the pending methods in a background thread (LGI first, the slow fits last)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._solve_all, name="lgi-preview-solve", daemon=True)
            self._thread.start()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until every method is solved (or failed); False on timeout."""
        if self._thread is None:
            self.start()
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def close(self) -> None:
        self._stop.set()

    def _solve_all(self) -> None:
        order = [k for k in ("lgi", "blendshape-ict", "rbf", "blendshape-dataset") if self.status.get(k) == "pending"]
        for key in order:
            if self._stop.is_set():
                return
            self.status[key] = "solving"
            start = time.perf_counter()
            try:
                with self._locks[key]:
                    if key == "lgi":
                        verts = solve(self.index, self.markers, backend=self.backend).vertices
                    else:
                        verts = self._baselines[key].solve(self.markers)
                self.vertices[key] = np.ascontiguousarray(verts, dtype=np.float32)
                self.seconds[key] = time.perf_counter() - start
                self.status[key] = "ready"
                if key == "lgi":  # edits re-solve one frame: its set of markers is then already prepared
                    with self._locks[key]:
                        prepare_frame_solves(self.index, ~missing_markers(self.markers), backend=self.backend,
                                             params=EDIT_PARAMS)
            except Exception as exc:  # shown in the page; the other methods go on
                self.errors[key] = f"{type(exc).__name__}: {exc}"
                self.status[key] = "failed"

    # -------------------------------------------------------------- what the endpoints return
    def meta(self) -> dict:
        keys = [k for k in m.METHODS if k in self.status] + (["truth"] if "truth" in self.status else [])
        return {
            "take": self.name, "n_frames": self.n_frames, "n_vertices": int(self.index.n_vertices),
            "n_bundles": int(self.index.n_bundles), "region": self.region, "fps": self.fps,
            "first_frame": self.first_frame, "units_per_mm": m.UNITS_PER_MM, "vmax_mm": self.vmax_mm,
            "camera": self.camera, "bundle_names": [str(n) for n in self.index.bundle_names],
            "methods": [{"key": k, "label": m.LABELS[k], "status": self.status[k],
                         "seconds": self.seconds.get(k), "error": self.errors.get(k)} for k in keys],
        }

    def frames(self, method: str, start: int, count: int) -> bytes:
        if method not in self.status:
            raise KeyError(f"no method {method!r}; known: {sorted(self.status)}")
        if self.status[method] != "ready":
            raise LookupError(f"{method} is {self.status[method]}")
        if not (0 <= start < self.n_frames) or not (1 <= count <= MAX_FRAMES_PER_REQUEST):
            raise ValueError(f"frames {start}+{count} outside the take's {self.n_frames} frames")
        return self.vertices[method][start:start + count].tobytes()

    def solve_frame(self, frame: int, method: str, markers) -> tuple[np.ndarray, float]:
        """Re-solve one frame from edited markers; (V, 3) float32 vertices and seconds."""
        if not 0 <= int(frame) < self.n_frames:
            raise ValueError(f"frame {frame} outside the take's {self.n_frames} frames")
        if method != "lgi" and method not in self._baselines:
            raise ValueError(f"cannot re-solve {method!r}: choose one of {['lgi', *self._baselines]}")
        if not isinstance(markers, list) or len(markers) != self.index.n_bundles:
            raise ValueError(f"markers must be a list of {self.index.n_bundles} [x, y, z] or null")
        array = np.full((1, self.index.n_bundles, 3), np.nan)
        for j, value in enumerate(markers):
            if value is None:
                continue
            if not (isinstance(value, list) and len(value) == 3 and all(isinstance(c, (int, float)) for c in value)):
                raise ValueError(f"marker {j} must be [x, y, z] or null, got {value!r}")
            array[0, j] = value
        start = time.perf_counter()
        with self._locks[method]:
            if method == "lgi":
                verts = solve(self.index, array, backend=self.backend, params=EDIT_PARAMS).vertices[0]
            else:
                verts = self._baselines[method].solve(array)[0]
        return np.ascontiguousarray(verts, dtype=np.float32), time.perf_counter() - start


def _static(name: str) -> bytes:
    return resources.files("lgi_gpu.viz").joinpath("static", name).read_bytes()


class _Handler(BaseHTTPRequestHandler):
    server_version = "lgi-preview"
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # quiet: the command prints its own lines
        if self.server.verbose:
            super().log_message(format, *args)

    def _send(self, status: int, body: bytes, content_type: str, headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, value) -> None:
        self._send(status, json.dumps(value).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"error": message})

    def do_GET(self):  # noqa: N802 (http.server's naming)
        self.server.touch()
        url = urlparse(self.path)
        session = self.server.session
        try:
            if url.path in STATIC:
                name, kind = STATIC[url.path]
                self._send(HTTPStatus.OK, _static(name), kind)
            elif url.path == "/api/meta":
                self._json(HTTPStatus.OK, session.meta())
            elif url.path == "/api/triangles":
                self._send(HTTPStatus.OK, session.triangles.tobytes(), "application/octet-stream")
            elif url.path == "/api/markers":
                self._send(HTTPStatus.OK, session.markers.tobytes(), "application/octet-stream")
            elif url.path == "/api/frames":
                query = parse_qs(url.query)
                method = query.get("method", ["lgi"])[0]
                start = int(query.get("start", ["0"])[0])
                count = int(query.get("count", ["1"])[0])
                self._send(HTTPStatus.OK, session.frames(method, start, count), "application/octet-stream")
            elif url.path == "/favicon.ico":
                self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
            else:
                self._error(HTTPStatus.NOT_FOUND, f"no such page: {url.path}")
        except KeyError as exc:
            self._error(HTTPStatus.NOT_FOUND, str(exc.args[0]))
        except LookupError as exc:
            self._error(HTTPStatus.CONFLICT, str(exc))
        except ValueError as exc:
            self._error(HTTPStatus.BAD_REQUEST, str(exc))

    def do_POST(self):  # noqa: N802
        self.server.touch()
        url = urlparse(self.path)
        length = int(self.headers.get("Content-Length") or 0)
        if length > MAX_BODY:
            self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"body over {MAX_BODY} bytes")
            self.close_connection = True
            return
        body = self.rfile.read(length) if length else b""
        if url.path == "/api/shutdown":
            self._json(HTTPStatus.OK, {"stopping": True})
            self.server.stop_async()
            return
        if url.path != "/api/solve":
            self._error(HTTPStatus.NOT_FOUND, f"no such endpoint: {url.path}")
            return
        try:
            request = json.loads(body or b"{}")
            if not isinstance(request, dict):
                raise ValueError("the body must be a JSON object")
            vertices, seconds = self.server.session.solve_frame(int(request.get("frame", -1)),
                                                                str(request.get("method", "lgi")),
                                                                request.get("markers"))
        except (ValueError, TypeError) as exc:
            self._error(HTTPStatus.BAD_REQUEST, str(exc))
            return
        except Exception as exc:  # a failed solve is reported to the page, the server goes on
            self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"{type(exc).__name__}: {exc}")
            return
        self._send(HTTPStatus.OK, vertices.tobytes(), "application/octet-stream",
                   {"X-Solve-Seconds": f"{seconds:.4f}", "Access-Control-Expose-Headers": "X-Solve-Seconds"})


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address, session, verbose):
        super().__init__(address, _Handler)
        self.session = session
        self.verbose = verbose
        self.last_request = time.monotonic()
        self._stopping = threading.Event()

    def touch(self):
        self.last_request = time.monotonic()

    def stop_async(self):
        if not self._stopping.is_set():
            self._stopping.set()
            threading.Thread(target=self.shutdown, daemon=True).start()


class _Server6(_Server):
    address_family = socket.AF_INET6


class PreviewServer:
    """The preview's HTTP server on the loopback interface.

    Parameters
    ----------
    session : PreviewSession
    host : str
        127.0.0.1, localhost or ::1; anything else is refused (the page has no authentication).
    port : int
        0 picks a free port (see :attr:`url`).
    max_idle : float, optional
        Seconds without a request after which the server stops by itself.
    """

    def __init__(self, session: PreviewSession, *, host: str = "127.0.0.1", port: int = 8765,
                 max_idle: float | None = None, verbose: bool = False) -> None:
        if host not in LOOPBACK:
            raise ValueError(f"the preview serves on the loopback interface only ({', '.join(LOOPBACK)}), not {host!r}")
        server_class = _Server6 if host == "::1" else _Server
        try:
            self._server = server_class((host, int(port)), session, verbose)
        except OSError as exc:
            raise ValueError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self.session = session
        self.max_idle = max_idle
        self._thread: threading.Thread | None = None
        self._watchdog: threading.Thread | None = None
        self.stopped = threading.Event()

    @property
    def port(self) -> int:
        return int(self._server.server_address[1])

    @property
    def url(self) -> str:
        host = self._server.server_address[0]
        return f"http://[{host}]:{self.port}/" if ":" in host else f"http://{host}:{self.port}/"

    def start(self) -> "PreviewServer":
        """Serve in a background thread and start solving the take."""
        self.session.start()
        self._thread = threading.Thread(target=self._serve, name="lgi-preview-http", daemon=True)
        self._thread.start()
        if self.max_idle:
            self._watchdog = threading.Thread(target=self._watch_idle, name="lgi-preview-idle", daemon=True)
            self._watchdog.start()
        return self

    def _serve(self) -> None:
        try:
            self._server.serve_forever(poll_interval=0.2)
        finally:
            self._server.server_close()
            self.session.close()
            self.stopped.set()

    def _watch_idle(self) -> None:
        while not self.stopped.wait(min(5.0, self.max_idle / 4)):
            if time.monotonic() - self._server.last_request > self.max_idle:
                self._server.stop_async()
                return

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the server has stopped; False on timeout."""
        return self.stopped.wait(timeout)

    def stop(self, timeout: float = 10.0) -> None:
        """Stop serving and release the port."""
        if self._thread is None:
            self._server.server_close()
            self.stopped.set()
            return
        self._server.stop_async()
        self._thread.join(timeout)

    def __enter__(self) -> "PreviewServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# ------------------------------------------------------------------------------------- command

def session_from_args(args) -> PreviewSession:
    if args.index:
        index = load_index(args.index)
    else:
        print(f"building the default index ({args.poses} range-of-motion poses, default layout) ...")
        dataset = default_dataset(n_poses=args.poses)
        index = build_index(dataset, default_layout(dataset), progress=not args.quiet)
    methods = ["lgi"] + ([] if args.no_baselines else list(m.METHODS[1:]))
    solved = {}
    if args.result:
        solved["lgi"] = read_result(args.result)["vertices"]
    if args.markers:
        markers = read_take_for_index(index, args.markers).markers
        truth = None
        if args.truth:
            truth = read_truth(args.truth)
        name = str(args.markers)
        first = 0
        fps = args.fps or 30.0
    else:
        take = m.embedded_take(index, args.take, frames=args.frames, start=args.start, seed=args.seed)
        markers, truth, name, first, fps = take.markers, take.truth, take.name, args.start, args.fps or take.fps
    if "lgi" in solved and solved["lgi"].shape[0] != markers.shape[0]:
        raise ValueError(f"{args.result}: {solved['lgi'].shape[0]} frames, the markers have {markers.shape[0]}")
    return PreviewSession(index, markers, truth=truth, name=name, fps=fps, first_frame=first, methods=methods,
                          solved=solved, backend=args.backend)
