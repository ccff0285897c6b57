"""Offscreen renders of solved takes: shaded meshes, marker dots, error heatmaps, PNG frames and MP4.

Rendering runs in a headless OpenGL context (moderngl, ``backend="egl"``): Mesa llvmpipe on a
machine without a GPU, the NVIDIA driver where there is one. Images are (H, W, 3) uint8 RGB arrays,
written as PNG and, for a sequence, as MP4 (OpenCV ``VideoWriter``, codec ``mp4v``).

``lgi render`` draws the frames of a result NPZ (``lgi solve``) with the index file's mesh; with
``--markers`` the take it was solved from (any format the solve reads, the solve's head motion
removed; without it the stabilised markers the result stores), with ``--truth-take`` or ``--truth`` an error heatmap
against ground truth, and with ``--baselines`` the baselines side by side.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lgi_gpu.io.npz import NPZ_READ_ERRORS, read_error_text, require_npz_archive


class RenderError(ValueError):
    """No headless OpenGL context could be made (a missing EGL driver)."""


__all__ = ["RenderError", "Camera", "MeshRenderer", "error_colors", "colour_bar", "label", "side_by_side",
           "write_video", "read_result",]

SKIN = (0.84, 0.70, 0.62)  # base colour of the shaded mesh, sRGB
MARKER_COLOUR = (0.05, 0.85, 0.95)
OUTSIDE_REGION = (0.62, 0.62, 0.64)  # heatmap colour where no error is measured
# A sequential ramp from a light neutral (no error) through orange to dark red: low error leaves the
# shading readable, high error stands out. (position, RGB)
_RAMP = np.array([
    (0.00, 0.93, 0.93, 0.93),
    (0.20, 0.99, 0.89, 0.56),
    (0.45, 0.99, 0.63, 0.27),
    (0.70, 0.90, 0.22, 0.12),
    (1.00, 0.45, 0.00, 0.13),
])


# ------------------------------------------------------------------------------------- geometry

def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit area-weighted vertex normals."""
    p = np.asarray(vertices, dtype=np.float32)
    face = np.cross(p[triangles[:, 1]] - p[triangles[:, 0]], p[triangles[:, 2]] - p[triangles[:, 0]])
    normals = np.zeros_like(p)
    for corner in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(triangles[:, corner], weights=face[:, axis], minlength=len(p))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


def _look_at(eye, target, up) -> np.ndarray:
    f = target - eye
    f = f / np.linalg.norm(f)
    s = np.cross(f, up)
    s = s / np.linalg.norm(s)
    u = np.cross(s, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -f
    view[:3, 3] = -view[:3, :3] @ eye
    return view


def _perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(fov_y / 2.0)
    proj = np.zeros((4, 4))
    proj[0, 0], proj[1, 1] = f / aspect, f
    proj[2, 2], proj[2, 3] = (far + near) / (near - far), 2.0 * far * near / (near - far)
    proj[3, 2] = -1.0
    return proj


class Camera:
    """A perspective camera orbiting a target (y up, the face looking down +z at yaw = pitch = 0).

    Parameters
    ----------
    target : (3,) float array
    distance : float
    yaw, pitch : float
        Degrees: yaw turns about +y (positive shows the face's left), pitch about the camera's x.
    fov : float
        Vertical field of view in degrees.
    """

    def __init__(self, target, distance: float, *, yaw: float = 0.0, pitch: float = 0.0, fov: float = 22.0):
        self.target = np.asarray(target, dtype=np.float64)
        self.distance = float(distance)
        self.yaw, self.pitch, self.fov = float(yaw), float(pitch), float(fov)

    @classmethod
    def framing(cls, points, *, aspect: float, yaw: float = 0.0, pitch: float = 0.0, fov: float = 22.0,
                margin: float = 1.08) -> "Camera":
        """A camera whose view holds the bounding box of ``points`` (N, 3)."""
        points = np.asarray(points, dtype=np.float64)
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo)
        half_fov_y = math.radians(fov) / 2.0
        half_fov_x = math.atan(math.tan(half_fov_y) * aspect)
        distance = margin * max(half[1] / math.tan(half_fov_y), half[0] / math.tan(half_fov_x)) + half[2]
        return cls(centre, distance, yaw=yaw, pitch=pitch, fov=fov)

    def eye(self) -> np.ndarray:
        yaw, pitch = math.radians(self.yaw), math.radians(self.pitch)
        direction = np.array([math.sin(yaw) * math.cos(pitch), math.sin(pitch), math.cos(yaw) * math.cos(pitch)])
        return self.target + self.distance * direction

    def matrices(self, aspect: float) -> tuple[np.ndarray, np.ndarray]:
        """(view, projection) 4x4 float64 matrices."""
        view = _look_at(self.eye(), self.target, np.array([0.0, 1.0, 0.0]))
        near = max(self.distance * 0.05, 1e-3)
        return view, _perspective(math.radians(self.fov), aspect, near, self.distance * 4.0)


# ------------------------------------------------------------------------------------- colours

def error_colors(errors_mm: np.ndarray, vmax_mm: float, *, region: int | None = None) -> np.ndarray:
    """(V, 3) float32 heatmap colours of per-vertex errors; vertices past ``region`` are grey."""
    errors_mm = np.asarray(errors_mm, dtype=np.float64)
    t = np.clip(errors_mm / max(float(vmax_mm), 1e-12), 0.0, 1.0)
    colours = np.stack([np.interp(t, _RAMP[:, 0], _RAMP[:, c]) for c in (1, 2, 3)], axis=1)
    if region is not None:
        colours[int(region):] = OUTSIDE_REGION
    return colours.astype(np.float32)


def ramp_rgb(t: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB of the heatmap ramp at ``t`` in [0, 1]."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    return np.round(255 * np.stack([np.interp(t, _RAMP[:, 0], _RAMP[:, c]) for c in (1, 2, 3)], axis=-1)).astype(np.uint8)


def _text(image: np.ndarray, text: str, origin, scale: float, colour=(20, 20, 20), thickness: int = 1,
          outline=None) -> None:
    import cv2  # heavy, imported on use: loads OpenCV

    if outline is not None:
        cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, outline, thickness + 2, cv2.LINE_AA)
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def colour_bar(height: int, vmax_mm: float, *, title: str = "error", units: str = "mm") -> np.ndarray:
    """(height, W, 3) uint8: a white strip with the heatmap's colour bar, 0 at the bottom."""
    scale = max(0.4, height / 1300)
    width = int(round(110 * scale / 0.43))
    image = np.full((height, width, 3), 255, np.uint8)
    bar_h, bar_w = int(0.5 * height), max(12, width // 6)
    x0, y0 = int(0.12 * width), (height - bar_h) // 2
    ramp = ramp_rgb(np.linspace(1.0, 0.0, bar_h))  # top = vmax
    image[y0:y0 + bar_h, x0:x0 + bar_w] = ramp[:, None, :]
    image[y0 - 1, x0 - 1:x0 + bar_w + 1] = image[y0 + bar_h, x0 - 1:x0 + bar_w + 1] = 40
    image[y0:y0 + bar_h, x0 - 1] = image[y0:y0 + bar_h, x0 + bar_w] = 40
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(y0 + bar_h - 1 - frac * (bar_h - 1))
        image[y, x0 + bar_w:x0 + bar_w + 5] = 40
        text = f"{frac * vmax_mm:.2f}" + ("+" if frac == 1.0 else "")
        _text(image, text, (x0 + bar_w + 8, y + int(5 * scale / 0.43)), scale)
    _text(image, title, (x0 - 2, y0 - int(34 * scale / 0.43)), scale * 1.1, thickness=2)
    _text(image, f"({units})", (x0 - 2, y0 - int(12 * scale / 0.43)), scale)
    return image


def label(image: np.ndarray, lines) -> np.ndarray:
    """The image under a white header band holding text lines (the first one bold)."""
    lines = [lines] if isinstance(lines, str) else list(lines)
    w = image.shape[1]
    scale = max(0.42, w / 1000)
    step = int(round(26 * scale / 0.48))
    band = np.full((step * len(lines) + step // 2, w, 3), 255, np.uint8)
    for i, line in enumerate(lines):
        _text(band, str(line), (int(10 * scale / 0.48), int(step * (i + 0.8))), scale * (1.15 if i == 0 else 1.0),
              thickness=2 if i == 0 else 1)
    return np.concatenate([band, image], axis=0)


def side_by_side(images, *, gap: int = 4, background: int = 255) -> np.ndarray:
    """Concatenate images of one height horizontally with a gap."""
    images = list(images)
    h = max(i.shape[0] for i in images)
    parts = []
    for k, image in enumerate(images):
        if image.shape[0] != h:
            pad = np.full((h - image.shape[0],) + image.shape[1:], background, np.uint8)
            image = np.concatenate([image, pad])
        parts.append(image)
        if k + 1 < len(images):
            parts.append(np.full((h, gap, 3), background, np.uint8))
    return np.concatenate(parts, axis=1)


# ------------------------------------------------------------------------------------- renderer

_MESH_VS = """
#version 330
uniform mat4 mvp;
uniform mat4 view;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
out vec3 v_view_pos;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_normal = mat3(view) * in_normal;
    v_view_pos = (view * vec4(in_pos, 1.0)).xyz;
    v_color = in_color;
}
"""

_MESH_FS = """
#version 330
in vec3 v_normal;
in vec3 v_color;
in vec3 v_view_pos;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    vec3 v = normalize(-v_view_pos);
    // Lights fixed to the camera: a key from the upper left, a fill from the right, a rim from above.
    vec3 key = normalize(vec3(-0.45, 0.55, 0.75));
    vec3 fill = normalize(vec3(0.7, 0.05, 0.6));
    vec3 top = normalize(vec3(0.0, 1.0, -0.2));
    float diffuse = 0.85 * max(dot(n, key), 0.0) + 0.22 * max(dot(n, fill), 0.0) + 0.10 * max(dot(n, top), 0.0);
    float spec = pow(max(dot(n, normalize(key + v)), 0.0), 40.0) * 0.10;
    vec3 albedo = pow(v_color, vec3(2.2));  // colours are given in sRGB; light in linear space
    vec3 lin = albedo * (0.07 + diffuse) + vec3(spec);
    f_color = vec4(pow(clamp(lin, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}
"""

_POINT_VS = """
#version 330
uniform mat4 mvp;
uniform float point_size;
in vec3 in_pos;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    gl_Position.z -= 0.004 * gl_Position.w;  // drawn over the skin they sit on
    gl_PointSize = point_size;
}
"""

_POINT_FS = """
#version 330
uniform vec3 colour;
out vec4 f_color;
void main() {
    vec2 c = gl_PointCoord * 2.0 - 1.0;
    float r = dot(c, c);
    if (r > 1.0) discard;
    f_color = vec4(r > 0.45 ? vec3(0.03) : colour, 1.0);
}
"""


class MeshRenderer:
    """Offscreen renderer of one mesh topology (context manager; ``close()`` frees the GL context).

    Parameters
    ----------
    triangles : (T, 3) int array
    width, height : int
        Output image size in pixels.
    supersample : int
        Rendered at this many times the size and averaged down (anti-aliasing).
    background : (3,) float
        Background colour, RGB in [0, 1].
    ctx : moderngl.Context, optional
        An existing context; by default a standalone EGL one is created.
    """

    def __init__(self, triangles, *, width: int = 640, height: int = 720, supersample: int = 2,
                 background=(0.97, 0.97, 0.975), ctx=None) -> None:
        import moderngl  # heavy, imported on use: loads moderngl

        triangles = np.ascontiguousarray(triangles, dtype=np.int32)
        if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.size == 0:
            raise ValueError(f"triangles must be a non-empty (T, 3) array, got shape {triangles.shape}")
        if width < 16 or height < 16:
            raise ValueError(f"image size must be at least 16 x 16, got {width} x {height}")
        self.triangles = triangles
        self.n_vertices = int(triangles.max()) + 1
        self.width, self.height, self.supersample = int(width), int(height), max(1, int(supersample))
        self.background = tuple(float(c) for c in background)
        self._own_ctx = ctx is None
        if ctx is None:
            try:
                ctx = moderngl.create_standalone_context(backend="egl")
            except Exception as exc:  # no EGL driver: say what to install
                raise RenderError(f"cannot create a headless OpenGL (EGL) context: {exc}; install Mesa's EGL "
                                   "driver (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri)") from None
        self.ctx = ctx
        size = (self.width * self.supersample, self.height * self.supersample)
        self._fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, 4)],
                                    depth_attachment=ctx.depth_renderbuffer(size))
        self._mesh_prog = ctx.program(vertex_shader=_MESH_VS, fragment_shader=_MESH_FS)
        self._point_prog = ctx.program(vertex_shader=_POINT_VS, fragment_shader=_POINT_FS)
        nbytes = self.n_vertices * 12
        self._pos = ctx.buffer(reserve=nbytes, dynamic=True)
        self._nrm = ctx.buffer(reserve=nbytes, dynamic=True)
        self._col = ctx.buffer(reserve=nbytes, dynamic=True)
        self._ibo = ctx.buffer(triangles.tobytes())
        self._vao = ctx.vertex_array(self._mesh_prog, [(self._pos, "3f", "in_pos"), (self._nrm, "3f", "in_normal"),
                                                       (self._col, "3f", "in_color")], index_buffer=self._ibo)
        self._points = None
        self._points_capacity = 0
        self._point_vao = None

    def __enter__(self) -> "MeshRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.ctx is None:
            return
        for obj in (self._point_vao, self._points, self._vao, self._ibo, self._pos, self._nrm, self._col,
                    self._mesh_prog, self._point_prog, self._fbo):
            if obj is not None:
                obj.release()
        if self._own_ctx:
            self.ctx.release()
        self.ctx = None

    @property
    def aspect(self) -> float:
        return self.width / self.height

    def render(self, vertices, camera: Camera, *, colors=None, markers=None, marker_colour=MARKER_COLOUR,
               marker_size: float = 7.0) -> np.ndarray:
        """One image of ``vertices`` (V, 3).

        Parameters
        ----------
        colors : (V, 3) float array or (3,), optional
            Per-vertex base colours in [0, 1] (a heatmap); default skin.
        markers : (J, 3) float array, optional
            Dots drawn at these points; rows with NaN are skipped.
        marker_size : float
            Dot diameter in output pixels.

        Returns
        -------
        (H, W, 3) uint8 RGB
        """
        import moderngl  # heavy, imported on use: loads moderngl

        if self.ctx is None:
            raise RuntimeError("the renderer is closed")
        vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        if vertices.shape != (self.n_vertices, 3) and not (vertices.ndim == 2 and vertices.shape[0] >= self.n_vertices
                                                          and vertices.shape[1] == 3):
            raise ValueError(f"vertices must be ({self.n_vertices}, 3), got shape {vertices.shape}")
        vertices = vertices[: self.n_vertices]
        if not np.all(np.isfinite(vertices)):
            raise ValueError("vertices hold NaN or infinite values")
        if colors is None:
            colors = SKIN
        colors = np.asarray(colors, dtype=np.float32)
        if colors.ndim == 1:
            colors = np.broadcast_to(colors, (self.n_vertices, 3))
        colors = np.ascontiguousarray(colors[: self.n_vertices], dtype=np.float32)
        self._pos.write(vertices.tobytes())
        self._nrm.write(vertex_normals(vertices, self.triangles).tobytes())
        self._col.write(colors.tobytes())

        view, proj = camera.matrices(self.aspect)
        mvp = (proj @ view).astype(np.float32)
        self._fbo.use()
        self.ctx.viewport = (0, 0, self.width * self.supersample, self.height * self.supersample)
        self.ctx.clear(*self.background, 1.0)
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.PROGRAM_POINT_SIZE)
        self.ctx.disable(moderngl.CULL_FACE)
        # Uniform matrices are column-major in GL: pass the transpose of the row-major NumPy arrays.
        self._mesh_prog["mvp"].write(mvp.T.copy().tobytes())
        self._mesh_prog["view"].write(view.astype(np.float32).T.copy().tobytes())
        self._vao.render(moderngl.TRIANGLES)

        if markers is not None:
            markers = np.asarray(markers, dtype=np.float32).reshape(-1, 3)
            markers = np.ascontiguousarray(markers[np.all(np.isfinite(markers), axis=1)])
            if len(markers):
                if len(markers) > self._points_capacity:
                    for obj in (self._point_vao, self._points):
                        if obj is not None:
                            obj.release()
                    self._points_capacity = max(256, 2 * len(markers))
                    self._points = self.ctx.buffer(reserve=self._points_capacity * 12, dynamic=True)
                    self._point_vao = self.ctx.vertex_array(self._point_prog, [(self._points, "3f", "in_pos")])
                self._points.write(markers.tobytes())
                self._point_prog["mvp"].write(mvp.T.copy().tobytes())
                self._point_prog["point_size"].value = float(marker_size * self.supersample)
                self._point_prog["colour"].value = tuple(float(c) for c in marker_colour)
                self._point_vao.render(moderngl.POINTS, vertices=len(markers))

        size = (self.width * self.supersample, self.height * self.supersample)
        # RGBA is the renderbuffer's own layout: reading it is a copy, RGB would be a conversion.
        pixels = np.frombuffer(self._fbo.read(components=4), dtype=np.uint8)
        image = pixels.reshape(size[1], size[0], 4)[::-1, :, :3]  # GL rows run bottom-up
        if self.supersample > 1:
            import cv2  # heavy, imported on use: loads OpenCV

            image = cv2.resize(image, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(image)


def write_png(path, image: np.ndarray) -> Path:
    """Write an RGB image as PNG."""
    import cv2  # heavy, imported on use: loads OpenCV

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise ValueError(f"could not write {path}")
    return path


def write_video(path, images, fps: float) -> Path:
    """Write RGB images of one size as MP4 (codec mp4v)."""
    import cv2  # heavy, imported on use: loads OpenCV

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    count = 0
    try:
        for image in images:
            h, w = image.shape[:2]
            if writer is None:
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                if not writer.isOpened():
                    raise ValueError(f"OpenCV cannot write MP4 (mp4v) to {path}")
            writer.write(np.ascontiguousarray(image[..., ::-1]))
            count += 1
    finally:
        if writer is not None:
            writer.release()
    if count == 0:
        raise ValueError("no frames to write")
    return path


# ------------------------------------------------------------------------------------- takes

def read_result(path) -> dict:
    """A result NPZ written by ``lgi solve`` (:func:`lgi_gpu.cli.main.save_result`), as a dict of arrays."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"result file {str(path)!r} does not exist")
    require_npz_archive(path, "an lgi result", "write one with `lgi solve`")
    try:
        with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as data:
            result = {k: data[k] for k in data.files}
    except (*NPZ_READ_ERRORS, ValueError) as exc:
        raise ValueError(f"{path}: not a readable result NPZ ({read_error_text(exc)})") from None
    if "vertices" not in result or result["vertices"].ndim != 3:
        raise ValueError(f"{path}: not an lgi result (no (F, V, 3) 'vertices'); write one with `lgi solve`")
    return result


def read_truth(path) -> np.ndarray:
    """Ground-truth vertices from an NPZ: its ``vertices`` member, else its only member.

    Returns
    -------
    (F, V, 3) float array
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"ground-truth file {str(path)!r} does not exist")
    require_npz_archive(path, "a ground-truth NPZ", "save (F, V, 3) 'vertices' with np.savez")
    try:
        with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as data:
            if "vertices" in data.files:
                truth = np.asarray(data["vertices"])
            elif len(data.files) == 1:
                truth = np.asarray(data[data.files[0]])
            else:
                raise ValueError(f"{path}: a ground-truth NPZ needs a 'vertices' member; has {sorted(data.files)}")
    except (*NPZ_READ_ERRORS, ValueError) as exc:
        if isinstance(exc, ValueError) and str(path) in str(exc):   # our own refusal above
            raise
        raise ValueError(f"{path}: not a readable ground-truth NPZ ({read_error_text(exc)})") from None
    if truth.ndim != 3 or truth.shape[-1] != 3 or truth.dtype.kind not in "fiu" or not np.isfinite(truth).all():
        raise ValueError(f"{path}: ground truth must be finite (F, V, 3) vertices, got {truth.dtype} {truth.shape}")
    return truth


def per_vertex_errors_mm(pred: np.ndarray, truth: np.ndarray, units_per_mm: float = 0.1) -> np.ndarray:
    """(F, V) float32 Euclidean error per vertex, in mm."""
    return (np.linalg.norm(np.asarray(pred, np.float32) - np.asarray(truth, np.float32), axis=-1)
            / units_per_mm).astype(np.float32)


def default_camera(index_or_neutral, region: int | None, aspect: float, **kwargs) -> Camera:
    """A camera framing the narrow face area (the marker region) of the neutral."""
    neutral = np.asarray(getattr(index_or_neutral, "neutral", index_or_neutral))
    points = neutral[: region] if region else neutral
    return Camera.framing(points, aspect=aspect, **kwargs)


def render_panels(renderer: MeshRenderer, camera: Camera, panels, *, vmax_mm: float | None = None,
                  region: int | None = None, marker_size: float = 7.0) -> np.ndarray:
    """One image: panels side by side, each ``dict(title, vertices, errors=None, markers=None, lines=())``.

    Panels with ``errors`` (V,) in mm are heatmaps coloured to ``vmax_mm``; a colour bar strip
    follows the panels when any is.
    """
    images = []
    heat = any(p.get("errors") is not None for p in panels)
    for panel in panels:
        colours = None
        if panel.get("errors") is not None:
            colours = error_colors(panel["errors"], vmax_mm, region=region)
        image = renderer.render(panel["vertices"], camera, colors=colours, markers=panel.get("markers"),
                                marker_size=marker_size)
        images.append(label(image, [panel["title"], *panel.get("lines", ())]))
    if heat:
        images.append(colour_bar(images[0].shape[0], vmax_mm))
    return side_by_side(images)


def frame_selection(spec: str | None, n_frames: int) -> np.ndarray:
    if not spec:
        return np.arange(n_frames)
    try:
        parts = [int(p) if p.strip() else None for p in spec.split(":")]
    except ValueError:
        raise ValueError(f"--frames {spec!r}: expected START:STOP[:STEP] or a frame number") from None
    if len(parts) == 1:
        frames = np.array([parts[0]])
    elif len(parts) in (2, 3):
        frames = np.arange(n_frames)[slice(*parts)]
    else:
        raise ValueError(f"--frames {spec!r}: expected START:STOP[:STEP] or a frame number")
    if frames.size == 0 or frames.min() < 0 or frames.max() >= n_frames:
        raise ValueError(f"--frames {spec!r} selects no frame of the {n_frames} in the result")
    return frames
