// LGI preview: plays a take served by `lgi preview` (lgi_gpu/viz/preview.py) with WebGL2.
// Everything comes from the local server's /api endpoints; nothing is loaded from elsewhere.
"use strict";

(function () {
  const CHUNK = 16;                 // frames per /api/frames request
  const FOV = 22 * Math.PI / 180;   // vertical field of view, as the offscreen renderer
  const PICK_RADIUS = 10;           // CSS pixels around a marker that grab it
  const SKIN = [0.84, 0.70, 0.62];
  const OUTSIDE = [0.62, 0.62, 0.64];
  const RAMP = [[0.00, 0.93, 0.93, 0.93], [0.20, 0.99, 0.89, 0.56], [0.45, 0.99, 0.63, 0.27],
                [0.70, 0.90, 0.22, 0.12], [1.00, 0.45, 0.00, 0.13]];

  const $ = (id) => document.getElementById(id);
  const canvas = $("canvas");
  const statusEl = $("status");

  // ---------------------------------------------------------------- state
  const S = {
    meta: null, triangles: null, neutral: null, markers: null,
    nV: 0, nJ: 0, nF: 0, region: 0,
    cache: {},          // method -> Array(nF) of Float32Array (V*3) or undefined
    loading: {},        // method -> true while its chunks stream in
    edits: {},          // frame -> {markers: Float32Array(J*3), vertices: {method: Float32Array}}
    frame: 0, playing: false, playClock: 0, method: "lgi",
    showMarkers: true, heatmap: false, reference: "truth", vmax: 2.0,
    cam: { target: [0, 0, 0], distance: 50, yaw: 0, pitch: 0 }, camHome: null,
    drag: null, solving: false, queuedSolve: null, solves: 0, lastSolve: null,
    drawn: 0, dirty: true, ready: false, error: null,
  };

  function setStatus(text) { statusEl.textContent = text; }
  function fail(err) {
    S.error = String(err && err.message ? err.message : err);
    setStatus("error: " + S.error);
  }

  // ---------------------------------------------------------------- server
  async function getJSON(url) {
    const r = await fetch(url);
    if (!r.ok) throw new Error(url + ": " + r.status + " " + (await r.text()));
    return r.json();
  }
  async function getFloat32(url) {
    const r = await fetch(url);
    if (!r.ok) throw new Error(url + ": " + r.status + " " + (await r.text()));
    return new Float32Array(await r.arrayBuffer());
  }

  async function loadMethod(method) {
    if (S.loading[method] || !S.meta) return;
    const info = S.meta.methods.find((m) => m.key === method);
    if (!info || info.status !== "ready") return;
    S.loading[method] = true;
    const frames = S.cache[method] || (S.cache[method] = new Array(S.nF));
    const frameSize = S.nV * 3;
    try {
      // Start at the chunk holding the current frame, so playback can begin at once, then wrap around.
      const starts = [];
      for (let k = 0; k < S.nF; k += CHUNK) starts.push(k);
      const first = Math.floor(S.frame / CHUNK);
      const order = starts.slice(first).concat(starts.slice(0, first));
      for (const start of order) {
        if (start >= S.nF || frames[start] !== undefined) continue;
        const count = Math.min(CHUNK, S.nF - start);
        const data = await getFloat32(`/api/frames?method=${encodeURIComponent(method)}&start=${start}&count=${count}`);
        for (let i = 0; i < count; i++) frames[start + i] = data.subarray(i * frameSize, (i + 1) * frameSize);
        if (method === S.method || method === S.reference) S.dirty = true;
        updateStatus();
      }
    } finally {
      S.loading[method] = false;
    }
  }

  function loadedCount(method) {
    const frames = S.cache[method];
    if (!frames) return 0;
    let n = 0;
    for (let f = 0; f < S.nF; f++) if (frames[f] !== undefined) n++;
    return n;
  }

  async function refreshMeta() {
    S.meta = await getJSON("/api/meta");
    fillSelects();
    for (const m of S.meta.methods) if (m.status === "ready" && (m.key === S.method || m.key === S.reference)) loadMethod(m.key);
    const pending = S.meta.methods.some((m) => m.status === "pending" || m.status === "solving");
    if (pending) setTimeout(() => refreshMeta().catch(fail), 1500);
    updateStatus();
  }

  // ---------------------------------------------------------------- solving an edited frame
  function requestSolve(frame, method) {
    const edit = S.edits[frame];
    if (!edit || method === "truth") return;
    S.queuedSolve = { frame, method };
    pumpSolve();
  }

  async function pumpSolve() {
    if (S.solving || !S.queuedSolve) return;
    const { frame, method } = S.queuedSolve;
    S.queuedSolve = null;
    const edit = S.edits[frame];
    if (!edit || edit.solved[method] === edit.version) { pumpSolve(); return; }
    const version = edit.version;
    S.solving = true;
    updateStatus();
    const markers = [];
    for (let j = 0; j < S.nJ; j++) {
      const x = edit.markers[3 * j], y = edit.markers[3 * j + 1], z = edit.markers[3 * j + 2];
      markers.push(Number.isFinite(x) && Number.isFinite(y) && Number.isFinite(z) ? [x, y, z] : null);
    }
    try {
      const t0 = performance.now();
      const r = await fetch("/api/solve", {
        method: "POST", headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ frame, method, markers }),
      });
      if (!r.ok) throw new Error("solve: " + r.status + " " + (await r.text()));
      const vertices = new Float32Array(await r.arrayBuffer());
      if (S.edits[frame] === edit) {
        edit.vertices[method] = vertices;
        edit.solved[method] = version;
        S.solves += 1;
        S.lastSolve = { frame, method, serverSeconds: Number(r.headers.get("X-Solve-Seconds")),
                        roundTripMs: performance.now() - t0 };
        S.dirty = true;
      }
    } catch (err) {
      fail(err);
    } finally {
      S.solving = false;
      updateStatus();
      pumpSolve();
    }
  }

  // ---------------------------------------------------------------- what is shown
  function framesOf(method) { return S.cache[method]; }

  function verticesFor(method, frame) {
    const edit = S.edits[frame];
    if (edit && method !== "truth") {
      if (edit.vertices[method]) return edit.vertices[method];
    }
    const frames = framesOf(method);
    return frames ? frames[frame] : undefined;
  }

  function markersFor(frame) {
    const edit = S.edits[frame];
    if (edit) return edit.markers;
    return S.markers.subarray(frame * S.nJ * 3, (frame + 1) * S.nJ * 3);
  }

  // ---------------------------------------------------------------- WebGL
  const gl = canvas.getContext("webgl2", { antialias: true, preserveDrawingBuffer: true });
  if (!gl) { fail("this browser has no WebGL2"); return; }

  function compile(vsSource, fsSource) {
    const program = gl.createProgram();
    for (const [type, source] of [[gl.VERTEX_SHADER, vsSource], [gl.FRAGMENT_SHADER, fsSource]]) {
      const shader = gl.createShader(type);
      gl.shaderSource(shader, source);
      gl.compileShader(shader);
      if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(shader));
      gl.attachShader(program, shader);
    }
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
    return program;
  }

  const meshProgram = compile(`#version 300 es
    uniform mat4 mvp; uniform mat4 view;
    in vec3 in_pos; in vec3 in_normal; in vec3 in_color;
    out vec3 v_normal; out vec3 v_color; out vec3 v_view_pos;
    void main() {
      gl_Position = mvp * vec4(in_pos, 1.0);
      v_normal = mat3(view) * in_normal;
      v_view_pos = (view * vec4(in_pos, 1.0)).xyz;
      v_color = in_color;
    }`, `#version 300 es
    precision highp float;
    in vec3 v_normal; in vec3 v_color; in vec3 v_view_pos;
    out vec4 f_color;
    void main() {
      vec3 n = normalize(v_normal);
      if (!gl_FrontFacing) n = -n;
      vec3 v = normalize(-v_view_pos);
      vec3 key = normalize(vec3(-0.45, 0.55, 0.75));
      vec3 fill = normalize(vec3(0.7, 0.05, 0.6));
      vec3 top = normalize(vec3(0.0, 1.0, -0.2));
      float diffuse = 0.85 * max(dot(n, key), 0.0) + 0.22 * max(dot(n, fill), 0.0) + 0.10 * max(dot(n, top), 0.0);
      float spec = pow(max(dot(n, normalize(key + v)), 0.0), 40.0) * 0.10;
      vec3 lin = pow(v_color, vec3(2.2)) * (0.07 + diffuse) + vec3(spec);
      f_color = vec4(pow(clamp(lin, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
    }`);

  const pointProgram = compile(`#version 300 es
    uniform mat4 mvp; uniform float point_size;
    in vec3 in_pos; in float in_selected;
    out float v_selected;
    void main() {
      gl_Position = mvp * vec4(in_pos, 1.0);
      gl_Position.z -= 0.004 * gl_Position.w;
      gl_PointSize = point_size * (in_selected > 0.5 ? 1.6 : 1.0);
      v_selected = in_selected;
    }`, `#version 300 es
    precision mediump float;
    in float v_selected;
    out vec4 f_color;
    void main() {
      vec2 c = gl_PointCoord * 2.0 - 1.0;
      float r = dot(c, c);
      if (r > 1.0) discard;
      vec3 fill = v_selected > 0.5 ? vec3(1.0, 0.85, 0.1) : vec3(0.05, 0.85, 0.95);
      f_color = vec4(r > 0.45 ? vec3(0.03) : fill, 1.0);
    }`);

  const buffers = { pos: gl.createBuffer(), nrm: gl.createBuffer(), col: gl.createBuffer(), idx: gl.createBuffer(),
                    mpos: gl.createBuffer(), msel: gl.createBuffer() };
  const meshVao = gl.createVertexArray();
  const pointVao = gl.createVertexArray();

  function attribute(program, vao, buffer, name, size) {
    gl.bindVertexArray(vao);
    const loc = gl.getAttribLocation(program, name);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, gl.FLOAT, false, 0, 0);
  }

  function setupGeometry() {
    attribute(meshProgram, meshVao, buffers.pos, "in_pos", 3);
    attribute(meshProgram, meshVao, buffers.nrm, "in_normal", 3);
    attribute(meshProgram, meshVao, buffers.col, "in_color", 3);
    gl.bindVertexArray(meshVao);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.idx);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, S.triangles, gl.STATIC_DRAW);
    attribute(pointProgram, pointVao, buffers.mpos, "in_pos", 3);
    attribute(pointProgram, pointVao, buffers.msel, "in_selected", 1);
    gl.bindVertexArray(null);
  }

  // ---------------------------------------------------------------- maths
  function normalize(v) { const l = Math.hypot(v[0], v[1], v[2]) || 1; return [v[0] / l, v[1] / l, v[2] / l]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

  function eye() {
    const c = S.cam, cy = Math.cos(c.pitch), sy = Math.sin(c.pitch);
    const dir = [Math.sin(c.yaw) * cy, sy, Math.cos(c.yaw) * cy];
    return [c.target[0] + c.distance * dir[0], c.target[1] + c.distance * dir[1], c.target[2] + c.distance * dir[2]];
  }

  // Row-major 4x4 as in the Python renderer; transposed when given to GL.
  function viewMatrix() {
    const e = eye(), f = normalize(sub(S.cam.target, e));
    const s = normalize(cross(f, [0, 1, 0])), u = cross(s, f);
    return { s, u, f, e, m: [s[0], s[1], s[2], -dot(s, e), u[0], u[1], u[2], -dot(u, e),
                             -f[0], -f[1], -f[2], dot(f, e), 0, 0, 0, 1] };
  }
  function projMatrix(aspect) {
    const near = Math.max(S.cam.distance * 0.05, 1e-3), far = S.cam.distance * 4;
    const t = 1 / Math.tan(FOV / 2);
    return [t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (far + near) / (near - far), 2 * far * near / (near - far), 0, 0, -1, 0];
  }
  function mul(a, b) {
    const r = new Array(16).fill(0);
    for (let i = 0; i < 4; i++) for (let j = 0; j < 4; j++) for (let k = 0; k < 4; k++) r[4 * i + j] += a[4 * i + k] * b[4 * k + j];
    return r;
  }
  function transpose(a) {
    const r = new Float32Array(16);
    for (let i = 0; i < 4; i++) for (let j = 0; j < 4; j++) r[4 * j + i] = a[4 * i + j];
    return r;
  }

  // Screen position (CSS pixels in the canvas) and view depth of a world point.
  function project(p, view, proj) {
    const rect = canvas.getBoundingClientRect();
    const m = mul(proj, view);
    const x = m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3];
    const y = m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7];
    const w = m[12] * p[0] + m[13] * p[1] + m[14] * p[2] + m[15];
    return [(x / w * 0.5 + 0.5) * rect.width, (0.5 - y / w * 0.5) * rect.height, w];
  }

  // ---------------------------------------------------------------- per-frame buffers
  function normalsOf(pos) {
    const n = new Float32Array(pos.length), t = S.triangles;
    for (let k = 0; k < t.length; k += 3) {
      const a = 3 * t[k], b = 3 * t[k + 1], c = 3 * t[k + 2];
      const ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
      const vx = pos[c] - pos[a], vy = pos[c + 1] - pos[a + 1], vz = pos[c + 2] - pos[a + 2];
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      n[a] += nx; n[a + 1] += ny; n[a + 2] += nz;
      n[b] += nx; n[b + 1] += ny; n[b + 2] += nz;
      n[c] += nx; n[c + 1] += ny; n[c + 2] += nz;
    }
    for (let i = 0; i < n.length; i += 3) {
      const l = Math.hypot(n[i], n[i + 1], n[i + 2]) || 1;
      n[i] /= l; n[i + 1] /= l; n[i + 2] /= l;
    }
    return n;
  }

  function rampColour(t, out, o) {
    t = Math.min(1, Math.max(0, t));
    for (let k = 1; k < RAMP.length; k++) {
      if (t <= RAMP[k][0] || k === RAMP.length - 1) {
        const a = RAMP[k - 1], b = RAMP[k], u = (t - a[0]) / (b[0] - a[0]);
        out[o] = a[1] + u * (b[1] - a[1]); out[o + 1] = a[2] + u * (b[2] - a[2]); out[o + 2] = a[3] + u * (b[3] - a[3]);
        return;
      }
    }
  }

  function coloursFor(pos, frame) {
    const col = new Float32Array(pos.length);
    const ref = S.heatmap ? verticesFor(S.reference, frame) : undefined;
    if (!S.heatmap || !ref || S.reference === S.method) {
      for (let i = 0; i < col.length; i += 3) { col[i] = SKIN[0]; col[i + 1] = SKIN[1]; col[i + 2] = SKIN[2]; }
      return { col, stats: null };
    }
    const scale = 1 / (S.meta.units_per_mm * S.vmax);
    let sum = 0, max = 0;
    for (let v = 0; v < S.nV; v++) {
      const i = 3 * v;
      if (v >= S.region) { col[i] = OUTSIDE[0]; col[i + 1] = OUTSIDE[1]; col[i + 2] = OUTSIDE[2]; continue; }
      const d = Math.hypot(pos[i] - ref[i], pos[i + 1] - ref[i + 1], pos[i + 2] - ref[i + 2]);
      const mm = d / S.meta.units_per_mm;
      sum += mm; if (mm > max) max = mm;
      rampColour(d * scale, col, i);
    }
    return { col, stats: { mean: sum / S.region, max } };
  }

  // ---------------------------------------------------------------- drawing
  let lastStats = null;

  function resize() {
    const dpr = window.devicePixelRatio || 1, rect = canvas.getBoundingClientRect();
    const w = Math.max(1, Math.round(rect.width * dpr)), h = Math.max(1, Math.round(rect.height * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; S.dirty = true; }
  }

  function draw() {
    resize();
    const pos = verticesFor(S.method, S.frame);
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.97, 0.97, 0.975, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (!pos) return false;
    const view = viewMatrix().m, proj = projMatrix(canvas.width / canvas.height);
    const mvp = transpose(mul(proj, view));
    const { col, stats } = coloursFor(pos, S.frame);
    lastStats = stats;
    gl.enable(gl.DEPTH_TEST);
    gl.useProgram(meshProgram);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffers.pos); gl.bufferData(gl.ARRAY_BUFFER, pos, gl.DYNAMIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffers.nrm); gl.bufferData(gl.ARRAY_BUFFER, normalsOf(pos), gl.DYNAMIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffers.col); gl.bufferData(gl.ARRAY_BUFFER, col, gl.DYNAMIC_DRAW);
    gl.uniformMatrix4fv(gl.getUniformLocation(meshProgram, "mvp"), false, mvp);
    gl.uniformMatrix4fv(gl.getUniformLocation(meshProgram, "view"), false, transpose(view));
    gl.bindVertexArray(meshVao);
    gl.drawElements(gl.TRIANGLES, S.triangles.length, gl.UNSIGNED_INT, 0);
    if (S.showMarkers) {
      const all = markersFor(S.frame), mk = new Float32Array(all.length), sel = new Float32Array(S.nJ);
      let count = 0;
      for (let j = 0; j < S.nJ; j++) {  // missing (NaN) markers are not drawn
        if (!Number.isFinite(all[3 * j])) continue;
        mk[3 * count] = all[3 * j]; mk[3 * count + 1] = all[3 * j + 1]; mk[3 * count + 2] = all[3 * j + 2];
        sel[count] = S.drag && S.drag.marker === j ? 1 : 0;
        count += 1;
      }
      gl.useProgram(pointProgram);
      gl.bindBuffer(gl.ARRAY_BUFFER, buffers.mpos); gl.bufferData(gl.ARRAY_BUFFER, mk, gl.DYNAMIC_DRAW);
      gl.bindBuffer(gl.ARRAY_BUFFER, buffers.msel); gl.bufferData(gl.ARRAY_BUFFER, sel, gl.DYNAMIC_DRAW);
      gl.uniformMatrix4fv(gl.getUniformLocation(pointProgram, "mvp"), false, mvp);
      gl.uniform1f(gl.getUniformLocation(pointProgram, "point_size"), 7 * (window.devicePixelRatio || 1));
      gl.bindVertexArray(pointVao);
      gl.drawArrays(gl.POINTS, 0, count);
    }
    gl.bindVertexArray(null);
    return true;
  }

  function loop(now) {
    if (S.playing && S.nF > 0) {
      const dt = (now - (S.playClock || now)) / 1000;
      S.playClock = now;
      S.playAccum = (S.playAccum || 0) + dt * S.meta.fps;
      if (S.playAccum >= 1) {
        const next = (S.frame + Math.floor(S.playAccum)) % S.nF;
        S.playAccum -= Math.floor(S.playAccum);
        // Hold the frame until the shown method has it (chunks stream in ahead of the playhead).
        if (verticesFor(S.method, next)) setFrame(next, false);
      }
    }
    if (S.dirty) {
      const t0 = performance.now();
      if (draw()) { S.drawn += 1; S.dirty = false; S.drawMs = performance.now() - t0; }
      updateLabels();
    }
    requestAnimationFrame(loop);
  }

  // ---------------------------------------------------------------- controls
  function setFrame(f, stop = true) {
    f = Math.max(0, Math.min(S.nF - 1, Math.round(f)));
    if (stop) pause();
    if (f !== S.frame) { S.frame = f; S.dirty = true; }
    $("scrub").value = String(S.frame);
    $("reset-frame").disabled = !S.edits[S.frame];
    if (needsSolve(S.frame, S.method)) requestSolve(S.frame, S.method);
  }
  function needsSolve(frame, method) {
    const edit = S.edits[frame];
    return !!edit && method !== "truth" && edit.solved[method] !== edit.version;
  }
  function play() { if (S.nF > 1) { S.playing = true; S.playClock = 0; S.playAccum = 0; $("play").textContent = "Pause"; } }
  function pause() { S.playing = false; $("play").textContent = "Play"; }

  function fillSelects() {
    const method = $("method"), reference = $("reference");
    const entries = S.meta.methods.map((m) => [m.key, m.label + (m.status === "ready" ? "" : ` (${m.status}…)`), m.status]);
    for (const [select, current] of [[method, S.method], [reference, S.reference]]) {
      select.innerHTML = "";
      for (const [key, label, status] of entries) {
        const option = document.createElement("option");
        option.value = key; option.textContent = label; option.disabled = status !== "ready";
        select.appendChild(option);
      }
      select.value = current;
    }
    $("show-heatmap").disabled = S.meta.methods.filter((m) => m.status === "ready").length < 2;
  }

  function updateLabels() {
    const edited = S.edits[S.frame] ? " (edited)" : "";
    $("frame-label").textContent = `frame ${S.frame + S.meta.first_frame} / ${S.nF}${edited}`;
    const legend = $("legend");
    legend.style.display = S.heatmap && S.reference !== S.method ? "block" : "none";
    $("legend-max").textContent = S.vmax.toFixed(2) + "+";
    $("legend-mid").textContent = (S.vmax / 2).toFixed(2);
    updateStatus();
  }

  function updateStatus() {
    if (!S.meta || S.error) return;
    const parts = [];
    const loaded = loadedCount(S.method);
    if (loaded < S.nF) parts.push(`${S.method}: ${loaded}/${S.nF} frames loaded`);
    const pending = S.meta.methods.filter((m) => m.status !== "ready").map((m) => m.label + " " + m.status);
    if (pending.length) parts.push(pending.join(", "));
    if (S.solving) parts.push("solving…");
    else if (S.lastSolve) parts.push(`re-solved frame in ${S.lastSolve.serverSeconds.toFixed(2)} s`);
    if (lastStats) parts.push(`error vs ${S.reference}: mean ${lastStats.mean.toFixed(2)} mm, max ${lastStats.max.toFixed(2)} mm`);
    setStatus(parts.join(" · ") || "ready");
  }

  $("play").addEventListener("click", () => (S.playing ? pause() : play()));
  $("scrub").addEventListener("input", (e) => setFrame(Number(e.target.value)));
  $("method").addEventListener("change", (e) => {
    S.method = e.target.value; S.dirty = true; loadMethod(S.method);
    if (needsSolve(S.frame, S.method)) requestSolve(S.frame, S.method);
  });
  $("reference").addEventListener("change", (e) => { S.reference = e.target.value; S.dirty = true; loadMethod(S.reference); });
  $("show-markers").addEventListener("change", (e) => { S.showMarkers = e.target.checked; S.dirty = true; });
  $("show-heatmap").addEventListener("change", (e) => { S.heatmap = e.target.checked; S.dirty = true; loadMethod(S.reference); });
  $("vmax").addEventListener("change", (e) => { const v = Number(e.target.value); if (v > 0) { S.vmax = v; S.dirty = true; } });
  $("reset-frame").addEventListener("click", () => { delete S.edits[S.frame]; $("reset-frame").disabled = true; S.dirty = true; });
  $("reset-camera").addEventListener("click", () => { S.cam = JSON.parse(JSON.stringify(S.camHome)); S.dirty = true; });
  window.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" && e.target.type !== "checkbox") return;
    if (e.key === " ") { e.preventDefault(); S.playing ? pause() : play(); }
    else if (e.key === "ArrowRight") setFrame(S.frame + 1);
    else if (e.key === "ArrowLeft") setFrame(S.frame - 1);
  });
  window.addEventListener("resize", () => { S.dirty = true; });

  // Mouse: a press near a marker drags it; elsewhere it orbits. The wheel zooms.
  function pickMarker(x, y) {
    if (!S.showMarkers) return undefined;
    const view = viewMatrix().m, proj = projMatrix(canvas.width / canvas.height);
    const mk = markersFor(S.frame);
    let best, bestScore = Infinity;
    for (let j = 0; j < S.nJ; j++) {
      const p = [mk[3 * j], mk[3 * j + 1], mk[3 * j + 2]];
      if (!Number.isFinite(p[0])) continue;
      const [sx, sy, w] = project(p, view, proj);
      const d = Math.hypot(sx - x, sy - y);
      if (d <= PICK_RADIUS && w > 0) {
        const score = w + d * 1e-3;  // the nearest to the camera among those under the cursor
        if (score < bestScore) { bestScore = score; best = j; }
      }
    }
    return best;
  }

  function localXY(e) { const r = canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }

  canvas.addEventListener("mousedown", (e) => {
    if (!S.ready) return;
    const [x, y] = localXY(e);
    const marker = e.button === 0 ? pickMarker(x, y) : undefined;
    if (marker !== undefined) {
      pause();
      if (!S.edits[S.frame]) {
        S.edits[S.frame] = { markers: new Float32Array(markersFor(S.frame)), vertices: {}, solved: {}, version: 0 };
      }
      $("reset-frame").disabled = false;
    }
    S.drag = { x, y, marker, yaw: S.cam.yaw, pitch: S.cam.pitch };
    canvas.classList.add("dragging");
    S.dirty = true;
    e.preventDefault();
  });

  window.addEventListener("mousemove", (e) => {
    const [x, y] = localXY(e);
    if (!S.drag) {
      canvas.classList.toggle("over-marker", S.ready && pickMarker(x, y) !== undefined);
      return;
    }
    if (S.drag.marker === undefined) {
      S.cam.yaw = S.drag.yaw - (x - S.drag.x) * 0.01;
      S.cam.pitch = Math.max(-1.4, Math.min(1.4, S.drag.pitch + (y - S.drag.y) * 0.01));
    } else {
      moveMarker(S.drag.marker, x, y);
      S.edits[S.frame].version += 1;  // what was solved before is stale: shown until the new solve is back
      requestSolve(S.frame, S.method);
    }
    S.dirty = true;
  });

  window.addEventListener("mouseup", () => {
    if (S.drag && S.drag.marker !== undefined) requestSolve(S.frame, S.method);
    S.drag = null;
    canvas.classList.remove("dragging");
    S.dirty = true;
  });

  canvas.addEventListener("wheel", (e) => {
    S.cam.distance *= Math.exp(e.deltaY * 0.001);
    S.dirty = true;
    e.preventDefault();
  }, { passive: false });

  // Move marker j so that it sits under the cursor, at its depth from the camera.
  function moveMarker(j, x, y) {
    const mk = S.edits[S.frame].markers;
    const p = [mk[3 * j], mk[3 * j + 1], mk[3 * j + 2]];
    const { s, u, f, e } = viewMatrix();
    const rel = sub(p, e);
    const depth = dot(rel, f);
    const rect = canvas.getBoundingClientRect();
    const ndcX = (x / rect.width) * 2 - 1, ndcY = 1 - (y / rect.height) * 2;
    const half = Math.tan(FOV / 2) * depth;
    const vx = ndcX * half * (rect.width / rect.height), vy = ndcY * half;
    for (let a = 0; a < 3; a++) mk[3 * j + a] = e[a] + f[a] * depth + s[a] * vx + u[a] * vy;
  }

  // ---------------------------------------------------------------- start
  function paintLegend() {
    const stops = RAMP.slice().reverse().map(([t, r, g, b]) =>
      `rgb(${Math.round(255 * r)}, ${Math.round(255 * g)}, ${Math.round(255 * b)}) ${Math.round(100 * (1 - t))}%`);
    document.querySelector("#legend .ramp").style.background = `linear-gradient(to bottom, ${stops.join(", ")})`;
  }

  async function start() {
    paintLegend();
    S.meta = await getJSON("/api/meta");
    S.nV = S.meta.n_vertices; S.nJ = S.meta.n_bundles; S.nF = S.meta.n_frames; S.region = S.meta.region;
    S.vmax = S.meta.vmax_mm; $("vmax").value = S.vmax.toFixed(2);
    S.method = S.meta.methods[0].key;
    S.reference = S.meta.methods.some((m) => m.key === "truth") ? "truth" : S.meta.methods[0].key;
    $("title").textContent = `LGI preview: ${S.meta.take}`;
    const triangles = await fetch("/api/triangles");
    S.triangles = new Uint32Array(await triangles.arrayBuffer());
    S.markers = await getFloat32("/api/markers");
    S.cam = { target: S.meta.camera.target, distance: S.meta.camera.distance, yaw: 0, pitch: 0 };
    S.camHome = JSON.parse(JSON.stringify(S.cam));
    $("scrub").max = String(S.nF - 1);
    setupGeometry();
    fillSelects();
    S.ready = true;
    S.dirty = true;
    requestAnimationFrame(loop);
    await refreshMeta();
  }

  // Hooks for tests and scripting (read-only views and the same actions as the controls).
  window.lgiPreview = {
    state: S,
    get ready() { return S.ready && !!verticesFor(S.method, S.frame) && S.drawn > 0; },
    get frame() { return S.frame; },
    get playing() { return S.playing; },
    get solves() { return S.solves; },
    get busy() { return S.solving || !!S.queuedSolve; },
    currentVertices() { const v = verticesFor(S.method, S.frame); return v ? Array.from(v) : null; },
    markerScreen(j) {
      const mk = markersFor(S.frame);
      return project([mk[3 * j], mk[3 * j + 1], mk[3 * j + 2]], viewMatrix().m, projMatrix(canvas.width / canvas.height));
    },
    play, pause, setFrame,
    setMethod(key) { $("method").value = key; $("method").dispatchEvent(new Event("change")); },
  };

  start().catch(fail);
})();
