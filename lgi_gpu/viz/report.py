"""``lgi report``: one take through LGI and the baselines, as a self-contained HTML page.

The page holds the table of docs/BENCHMARK.md (vertex error mean / p95 / max in mm over the narrow face,
bundle residual, jitter against ground truth's own, frames per second), error-over-time plots,
heatmap renders at the worst frames, and the index statistics the paper's section 4.1 says let the
tetrahedral database evolve: points and tets per bundle, and how often each tet and each shape is
chosen. Images are embedded (PNG as data URIs): the file can be mailed or attached to a review.

With no arguments it runs the embedded default: the 300-pose ICT range-of-motion dataset and
default layout, take S07-001 (held out) through the non-linear actor, noisy markers with occlusion
gaps, the first ``--frames`` frames. ``--take`` may also name any take file ``lgi solve`` reads
(read the same way, ``--stabilise`` included); it has no ground truth, so the page reports the
bundle residual and jitter per method.
"""

from __future__ import annotations

import base64
import datetime
import html
import io
import platform
from pathlib import Path

import numpy as np

from lgi_gpu.evaluation.metrics import bundle_residual, fold_counts, jitter, never_flipped_triangles, vertex_errors
from lgi_gpu.io.atomic import atomic_open
from lgi_gpu.viz import methods as m
from lgi_gpu.viz.render import MeshRenderer, default_camera, per_vertex_errors_mm, render_panels

__all__ = ["compute_report", "write_html", "index_statistics",]

UNITS_PER_MM = m.UNITS_PER_MM
COLOURS = {"lgi": "#d62728", "blendshape-dataset": "#1f77b4", "blendshape-ict": "#2ca02c", "rbf": "#9467bd",
           "truth": "#444444"}


# ------------------------------------------------------------------------------------- numbers

def per_frame_errors(vertices: np.ndarray, truth: np.ndarray, region: int) -> np.ndarray:
    """(F, region) float32 per-vertex error in mm."""
    out = np.empty((vertices.shape[0], region), np.float32)
    for f in range(vertices.shape[0]):
        out[f] = np.linalg.norm(vertices[f, :region].astype(np.float64) - truth[f, :region], axis=1) / UNITS_PER_MM
    return out


def index_statistics(index, result=None) -> dict:
    """Index counts and, given an LGI solve result, how often each tet and shape is chosen.

    Returns
    -------
    dict with ``summary`` (counts), ``points_per_bundle`` and ``tets_per_bundle`` (J,) arrays and, with a
    result: ``tet_counts`` (chosen count per tet, T), ``shape_weight`` (barycentric weight summed per
    shape, S + 1), ``inside_fraction``, ``distinct_per_bundle`` (J,).
    """
    summary = index.summary()
    stats = {
        "summary": summary,
        "points_per_bundle": np.diff(index.cloud_offsets),
        "tets_per_bundle": np.diff(index.simplex_offsets),
    }
    if result is not None:
        simplex = np.asarray(result.simplex)
        chosen = simplex[simplex >= 0]
        counts = np.bincount(chosen, minlength=index.n_simplices)
        weights = np.asarray(result.weights)[simplex >= 0]
        shapes = np.asarray(result.shape_ids)[simplex >= 0]
        shape_weight = np.bincount(shapes.ravel(), weights=weights.ravel(), minlength=index.n_shapes)
        bundle_of = index.simplex_bundle
        used = np.flatnonzero(counts)
        distinct = np.bincount(bundle_of[used], minlength=index.n_bundles)
        present = np.asarray(result.present)
        stats.update(tet_counts=counts, shape_weight=shape_weight, distinct_per_bundle=distinct,
                     inside_fraction=float(np.asarray(result.inside)[present].mean()) if present.any() else float("nan"),
                     choices=int(chosen.size))
    return stats


def compute_report(index, take: m.Take, *, params: dict | None = None, backend: str = "auto",
                   build_seconds: float | None = None, tuning: str | None = None, log=print) -> dict:
    """Run every method on the take and gather what the page shows.

    Returns
    -------
    dict with ``rows`` (one per method: label, mean, p95, max, residual_max, residual_mean, jitter,
    folded_frames, folded_max, fps, seconds, params; and per frame: residual_per_frame, folds_per_frame),
    ``truth_jitter``, ``errors`` (method -> (F,) mean and max per frame), ``solved`` (method ->
    vertices), ``stats`` (:func:`index_statistics`), ``take``, ``params``, ``folds_counted`` (how many
    triangles the fold counts are over).
    """

    params = {**m.TUNED, **(params or {})}
    if log is not None:
        log(f"solving {take.markers.shape[0]} frames of {take.name} with LGI and the baselines")
    solved = m.run_methods(index, take.markers, params=params, backend=backend, log=log)
    layout = m.index_layout(index)
    region = index.marker_region
    n_frames = take.markers.shape[0]
    counted = never_flipped_triangles(index.neutral, index.shapes[1:], index.triangles)
    rows, errors = [], {}
    for key, value in solved.items():
        verts = value["vertices"]
        row = {"key": key, "label": m.LABELS[key], "seconds": value["seconds"],
               "fps": n_frames / value["seconds"] if value["seconds"] > 0 else float("nan"),
               "params": ", ".join(f"{k} {v:g}" for k, v in params.get(key, {}).items()) or
                         f"backend {value.get('backend', backend)}"}
        residual = bundle_residual(layout, verts, take.markers, units_per_mm=UNITS_PER_MM)
        row["residual_max"], row["residual_mean"] = residual["max"], residual["mean"]
        row["jitter"] = jitter(verts, region, units_per_mm=UNITS_PER_MM) if n_frames >= 3 else float("nan")
        folds = fold_counts(verts, index.neutral, index.triangles, counted)
        row["folded_frames"], row["folded_max"] = int((folds > 0).sum()), int(folds.max(initial=0))
        row["residual_per_frame"] = residual["frame_max"].tolist()
        row["folds_per_frame"] = folds.tolist()
        if take.truth is not None:
            row.update(vertex_errors(verts, take.truth, region, units_per_mm=UNITS_PER_MM))
            per_vertex = per_frame_errors(verts, take.truth, region)
            errors[key] = {"mean": per_vertex.mean(axis=1), "max": per_vertex.max(axis=1),
                           "p95": np.percentile(per_vertex, 95, axis=1)}
        rows.append(row)
    truth_jitter = (jitter(take.truth, region, units_per_mm=UNITS_PER_MM)
                    if take.truth is not None and n_frames >= 3 else float("nan"))
    stats = index_statistics(index, solved["lgi"]["result"] if "lgi" in solved else None)
    return {"rows": rows, "truth_jitter": truth_jitter, "errors": errors, "solved": solved, "stats": stats,
            "take": take, "params": params, "backend": backend, "build_seconds": build_seconds,
            "tuning": tuning or m.TUNING, "index": index, "folds_counted": int(counted.sum())}


# ------------------------------------------------------------------------------------- figures

def _png_data_uri(fig) -> str:
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # heavy, imported on use: loads matplotlib

    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _image_data_uri(image: np.ndarray) -> str:
    import cv2  # heavy, imported on use: loads OpenCV

    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError("could not encode a render as PNG")
    return "data:image/png;base64," + base64.b64encode(data.tobytes()).decode("ascii")


def error_plot(report: dict) -> str:
    """Mean and max vertex error per frame for each method, and missing markers per frame."""
    from matplotlib.figure import Figure  # heavy, imported on use: loads matplotlib

    take = report["take"]
    frames = take.frames if len(take.frames) == take.markers.shape[0] else np.arange(take.markers.shape[0])
    fig = Figure(figsize=(10, 6.2))
    axes = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [3, 3, 1.2]})
    for key, e in report["errors"].items():
        axes[0].plot(frames, e["mean"], color=COLOURS[key], label=m.LABELS[key], lw=1.4)
        axes[1].plot(frames, e["max"], color=COLOURS[key], lw=1.2)
    axes[0].set_ylabel("mean error (mm)")
    axes[1].set_ylabel("max error (mm)")
    axes[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), fontsize=8, ncol=4, frameon=False)
    missing = np.isnan(take.markers).any(axis=2).sum(axis=1)
    axes[2].bar(frames, missing, width=1.0, color="#999999")
    axes[2].set_ylabel("missing\nmarkers")
    axes[2].set_xlabel(f"frame of take {take.name}")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_ylim(bottom=0)
    axes[1].set_ylim(bottom=0)
    fig.tight_layout()
    return _png_data_uri(fig)


def per_frame_plot(report: dict) -> str:
    """Each method's largest bundle residual and its folded triangles, frame by frame (no ground truth
    needed: what a take of one's own can be checked with)."""
    from matplotlib.figure import Figure  # heavy, imported on use: loads matplotlib

    take = report["take"]
    frames = take.frames if len(take.frames) == take.markers.shape[0] else np.arange(take.markers.shape[0])
    fig = Figure(figsize=(10, 4.4))
    axes = fig.subplots(2, 1, sharex=True)
    for row in report["rows"]:
        colour = COLOURS.get(row["key"], "#777777")
        axes[0].plot(frames, row["residual_per_frame"], color=colour, label=row["label"], lw=1.2)
        axes[1].plot(frames, row["folds_per_frame"], color=colour, lw=1.2, drawstyle="steps-mid")
    axes[0].set_ylabel("largest bundle\nresidual (mm)")
    axes[1].set_ylabel("folded\ntriangles")
    axes[1].set_xlabel(f"frame of take {take.name}")
    axes[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), fontsize=8, ncol=4, frameon=False)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    fig.tight_layout()
    return _png_data_uri(fig)


def index_plot(stats: dict) -> str | None:
    """Tet usage: how many tets are chosen how often, and per bundle the tets used out of those built."""
    if "tet_counts" not in stats:
        return None
    from matplotlib.figure import Figure  # heavy, imported on use: loads matplotlib

    counts = stats["tet_counts"]
    used = np.sort(counts[counts > 0])[::-1]
    fig = Figure(figsize=(10, 3.6))
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(np.arange(1, used.size + 1), np.cumsum(used) / max(1, used.sum()), color="#d62728")
    ax1.set_xscale("log")
    ax1.set_xlabel("tets, most chosen first")
    ax1.set_ylabel("share of all choices")
    ax1.set_title(f"{used.size} of {counts.size} tets ever chosen", fontsize=10)
    ax1.grid(alpha=0.3)
    ax2.scatter(stats["tets_per_bundle"], np.maximum(stats["distinct_per_bundle"], 0.8), s=10, color="#1f77b4")
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_xlabel("tets in the bundle's index")
    ax2.set_ylabel("distinct tets chosen")
    ax2.set_title("per bundle", fontsize=10)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return _png_data_uri(fig)


def worst_frames(report: dict, count: int = 3) -> list[int]:
    """Row numbers of the take where some method is worst (by mean error), LGI's first."""
    chosen: list[int] = []
    for key in report["errors"]:
        for f in np.argsort(report["errors"][key]["mean"])[::-1]:
            if int(f) not in chosen:
                chosen.append(int(f))
                break
        if len(chosen) >= count:
            break
    return chosen


def heatmap_renders(report: dict, frames: list[int], *, width: int = 300, height: int = 360) -> list[tuple[int, str, float]]:
    """(row, data URI, vmax) per frame: every method's heatmap against ground truth, side by side."""

    index, take = report["index"], report["take"]
    if take.truth is None or not frames:
        return []
    region = index.marker_region
    out = []
    with MeshRenderer(index.triangles, width=width, height=height, supersample=2) as renderer:
        camera = default_camera(index, region, renderer.aspect)
        for f in frames:
            panels, peaks = [], []
            for key, value in report["solved"].items():
                errors = per_vertex_errors_mm(value["vertices"][f], take.truth[f])
                peaks.append(np.percentile(errors[:region], 99.5))
                panels.append({"title": m.SHORT_LABELS[key], "vertices": value["vertices"][f], "errors": errors,
                               "markers": take.markers[f],
                               "lines": [f"mean {errors[:region].mean():.2f}, max {errors[:region].max():.2f} mm"]})
            panels.append({"title": m.SHORT_LABELS["truth"], "vertices": take.truth[f], "lines": ["ground truth"]})
            vmax = float(max(0.5, max(peaks)))
            image = render_panels(renderer, camera, panels, vmax_mm=vmax, region=region, marker_size=5.0)
            out.append((f, _image_data_uri(image), vmax))
    return out


# ------------------------------------------------------------------------------------- page

_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1400px;
       color: #222; padding: 0 16px; }
h1 { font-size: 22px; margin-bottom: 4px; } h2 { font-size: 17px; margin-top: 28px; border-bottom: 1px solid #ddd; }
.meta { color: #666; font-size: 13px; }
table { border-collapse: collapse; font-size: 13px; margin: 8px 0; }
th, td { border: 1px solid #ccc; padding: 4px 9px; text-align: right; }
th { background: #f3f3f3; } td.name, th.name { text-align: left; }
tr.best td.best, td.best { font-weight: bold; background: #eef7ee; }
img { max-width: 100%; border: 1px solid #eee; }
.note { font-size: 13px; color: #444; max-width: 1000px; }
"""


def _fmt(value, spec=".3f") -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "&ndash;"
    return format(float(value), spec)


def _table(report: dict) -> str:
    rows = report["rows"]
    cols = [("mean", "mean (mm)", ".3f"), ("p95", "p95 (mm)", ".3f"), ("max", "max (mm)", ".3f"),
            ("residual_max", "bundle residual max (mm)", ".2e"), ("residual_mean", "bundle residual mean (mm)", ".2e"),
            ("jitter", "jitter (mm/frame²)", ".4f"), ("folded_frames", "frames with folds", ".0f"),
            ("folded_max", "most folded in a frame", ".0f"), ("fps", "frames/s", ".1f")]
    lower_better = {"mean", "p95", "max", "residual_max", "residual_mean", "folded_frames", "folded_max"}
    best = {}
    for key, _, _ in cols:
        values = [r.get(key) for r in rows if r.get(key) is not None and not np.isnan(r.get(key))]
        if values and key in lower_better:
            best[key] = min(values)
        elif values and key == "fps":
            best[key] = max(values)
        elif values and key == "jitter" and not np.isnan(report["truth_jitter"]):
            best[key] = min(values, key=lambda v: abs(v - report["truth_jitter"]))
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in cols)
    lines = [f"<table id='results'><tr><th class='name'>method</th>{head}<th class='name'>parameters</th></tr>"]
    for r in rows:
        cells = "".join(
            f"<td class='{'best' if key in best and r.get(key) == best[key] else ''}'>{_fmt(r.get(key), spec)}</td>"
            for key, _, spec in cols)
        lines.append(f"<tr data-method='{r['key']}'><td class='name'>{html.escape(r['label'])}</td>{cells}"
                     f"<td class='name'>{html.escape(r['params'])}</td></tr>")
    if not np.isnan(report["truth_jitter"]):
        blank = "<td>&ndash;</td>" * 5
        lines.append(f"<tr data-method='truth'><td class='name'>Ground truth</td>{blank}"
                     f"<td>{_fmt(report['truth_jitter'], '.4f')}</td>{'<td>&ndash;</td>' * 3}<td class='name'>"
                     "the actor's own motion</td></tr>")
    lines.append("</table>")
    return "\n".join(lines)


def _verdict(report: dict) -> str:
    rows = {r["key"]: r for r in report["rows"]}
    if "lgi" not in rows or "mean" not in rows["lgi"]:
        return ""
    others = [r for k, r in rows.items() if k != "lgi" and "mean" in r]
    parts = []
    for metric, name in (("mean", "mean"), ("p95", "95th percentile"), ("max", "max")):
        beaten = [r["label"] for r in others if r[metric] < rows["lgi"][metric]]
        if beaten:
            parts.append(f"on the {name} error LGI <b>loses</b> to {html.escape(', '.join(beaten))}")
        else:
            parts.append(f"on the {name} error LGI is best")
    return "<p class='note'>In this run: " + "; ".join(parts) + ".</p>"


def _stats_html(report: dict) -> str:
    stats, index = report["stats"], report["index"]
    s = stats["summary"]
    ppb, tpb = stats["points_per_bundle"], stats["tets_per_bundle"]
    rows = [("bundles (markers)", s["bundles"]), ("dataset shapes", s["shapes"]), ("mesh vertices", s["vertices"]),
            ("points kept (all bundles)", s["points_kept"]),
            ("points per bundle: min / mean / max", f"{ppb.min()} / {ppb.mean():.1f} / {ppb.max()}"),
            ("tets kept", s["simplices"]),
            ("tets per bundle: min / mean / max", f"{tpb.min()} / {tpb.mean():.0f} / {tpb.max()}"),
            ("grid entries", s["grid_entries"]), ("cloud ranks (rank: bundles)", s["ranks"])]
    if report.get("build_seconds") is not None:
        rows.append(("index build time", f"{report['build_seconds']:.1f} s"))
    extra = ""
    if "tet_counts" in stats:
        counts = stats["tet_counts"]
        used = counts[counts > 0]
        top = np.sort(used)[::-1]
        half = int(np.searchsorted(np.cumsum(top), 0.5 * top.sum()) + 1) if top.size else 0
        rows += [("bundle solves (frames x present markers)", stats["choices"]),
                 ("inside a tet (others projected onto the hull)", f"{100 * stats['inside_fraction']:.1f}%"),
                 ("tets ever chosen", f"{used.size} of {counts.size} ({100 * used.size / counts.size:.2f}%)"),
                 ("tets taking half of all choices", half),
                 ("tets chosen once", int(np.count_nonzero(used == 1))),
                 ("most chosen tet", f"{int(top[0]) if top.size else 0} times")]
        names = [str(n) for n in index.shape_names]
        weight = stats["shape_weight"]
        order = np.argsort(weight)[::-1]
        unused = int(np.count_nonzero(weight[1:] == 0))
        top_rows = "".join(f"<tr><td class='name'>{html.escape(names[i])}</td><td>{weight[i]:.1f}</td>"
                           f"<td>{100 * weight[i] / max(weight.sum(), 1e-12):.1f}%</td></tr>" for i in order[:12])
        top_tets = np.argsort(counts)[::-1][:8]
        tet_rows = "".join(
            f"<tr><td>{int(t)}</td><td class='name'>{html.escape(str(index.bundle_names[index.simplex_bundle[t]]))}</td>"
            f"<td class='name'>{html.escape(', '.join(names[k] for k in index.simplex_shapes[t]))}</td>"
            f"<td>{int(counts[t])}</td></tr>" for t in top_tets if counts[t] > 0)
        extra = (f"<p class='note'>Shapes by barycentric weight summed over all chosen tets "
                 f"({unused} of {len(names) - 1} dataset shapes got no weight in this take):</p>"
                 f"<table id='shape-usage'><tr><th class='name'>shape</th><th>summed weight</th><th>share</th></tr>"
                 f"{top_rows}</table>"
                 f"<p class='note'>Most chosen tets:</p><table id='tet-usage'><tr><th>tet</th><th class='name'>bundle"
                 f"</th><th class='name'>corner shapes</th><th>chosen</th></tr>{tet_rows}</table>")
    body = "".join(f"<tr><td class='name'>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
                   for k, v in rows)
    return f"<table id='index-stats'>{body}</table>{extra}"


def write_html(report: dict, path, *, n_worst: int = 3) -> Path:
    """Write the report page (one file, images embedded)."""
    take = report["take"]
    frames = take.markers.shape[0]
    missing = float(np.isnan(take.markers).any(axis=2).mean())
    start = int(take.frames[0]) if len(take.frames) else 0
    plot = error_plot(report) if report["errors"] else None
    iplot = index_plot(report["stats"])
    renders = heatmap_renders(report, worst_frames(report, n_worst))
    params = report["params"]
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>LGI report: {html.escape(take.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>LGI reconstruction report: take {html.escape(take.name)}</h1>",
        f"<p class='meta'>{frames} frames (take frames {start}&ndash;{start + frames - 1}, {take.fps:g} fps), "
        f"{report['index'].n_bundles} markers, {100 * missing:.1f}% of marker samples missing; "
        f"LGI backend {html.escape(str(report['solved'].get('lgi', {}).get('backend', report['backend'])))}; {html.escape(platform.node())}, "
        f"{datetime.datetime.now().isoformat(timespec='seconds')}</p>",
        "<h2>Results</h2>",
        "<p class='note'>Vertex error over the narrow face area against ground truth; bundle residual = distance "
        "from each given marker to its surface point on the reconstruction (LGI passes through the markers, "
        "noise included); jitter = mean norm of the vertex second difference, to compare with ground truth's "
        "own; frames/s = whole-take solve time on this machine. Best value per column in bold.</p>",
        _table(report),
        _verdict(report),
        f"<p class='note'>Baseline parameters: {html.escape(report['tuning'])}. Used here: "
        + html.escape("; ".join(f"{m.LABELS[k]} {', '.join(f'{a} {v:g}' for a, v in p.items())}"
                                for k, p in params.items() if k in report["solved"])) + ".</p>",
    ]
    if plot:
        parts += ["<h2>Error over time</h2>", f"<img id='error-plot' alt='error over time' src='{plot}'>"]
    parts += ["<h2>Residual and folds per frame</h2>",
              f"<p class='note'>Folded: a triangle whose normal points against the neutral's, counted over the "
              f"{report['folds_counted']:,} of {report['index'].triangles.shape[0]:,} triangles that no dataset shape "
              "folds (the dataset's own count there is 0). Per-frame values are in metrics.json.</p>",
              f"<img id='per-frame-plot' alt='residual and folds per frame' src='{per_frame_plot(report)}'>"]
    if renders:
        parts.append("<h2>Heatmaps at the worst frames</h2>")
        parts.append("<p class='note'>Each method against ground truth, one colour scale per row; dots are the "
                     "(noisy) markers given; grey: outside the narrow face, where no error is measured.</p>")
        for f, uri, vmax in renders:
            number = int(take.frames[f]) if len(take.frames) else f
            parts.append(f"<h3>frame {number} (colour scale 0&ndash;{vmax:.2f} mm)</h3>"
                         f"<img class='heatmap' alt='heatmaps at frame {number}' src='{uri}'>")
    parts += ["<h2>Index statistics</h2>",
              "<p class='note'>Counts of the local geometric index and how often its tets were chosen for this "
              "take: unused or rarely used tets and shapes are what the paper (section 4.1) proposes to prune "
              "as the database evolves.</p>",
              _stats_html(report)]
    if iplot:
        parts.append(f"<img id='index-plot' alt='tet usage' src='{iplot}'>")
    parts.append("</body></html>")
    path = Path(path)
    with atomic_open(path, "w", encoding="utf-8") as stream:
        stream.write("\n".join(parts))
    return path


def metrics_json(report: dict) -> dict:
    return {"take": report["take"].name, "frames": int(report["take"].markers.shape[0]),
            "truth_jitter": report["truth_jitter"], "params": report["params"],
            "rows": [{k: v for k, v in r.items()} for r in report["rows"]]}


# ------------------------------------------------------------------------------------- command
