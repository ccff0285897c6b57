"""Optional gap filling of marker trajectories.

Without it a missing marker stays NaN and the solve handles it (it re-weights the stitching over
the markers present). Filling is for takes whose gaps are short enough to be trusted, or whose
consumers want every marker:

* **short gaps** (at most ``max_short`` frames, seen on both sides): linear interpolation, or a
  cubic spline through up to ``context`` seen samples on each side;
* **long gaps** (and gaps at the start or end of the take): rigid fill. The marker's nearest
  neighbours that are seen both in the last frame the marker was seen and now give a rigid motion
  (Kabsch) from then to now, applied to the marker's last position; where the marker is seen again
  after the gap, the fill from that side is blended in linearly, so the filled run meets the
  trajectory at both ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from lgi_gpu.capture.stabilise import rigid_fit
from lgi_gpu.core.model import missing_markers

__all__ = ["GapReport", "find_gaps", "fill_gaps"]

NOT_FILLED, SHORT, RIGID = 0, 1, 2


@dataclass(frozen=True, eq=False)
class GapReport:
    """What :func:`fill_gaps` did.

    Attributes
    ----------
    filled : (F, J) int8
        0 not filled (present, or still missing), 1 interpolated (short gap), 2 rigid fill.
    still_missing : (F, J) bool
    """

    filled: np.ndarray
    still_missing: np.ndarray

    @property
    def n_short(self) -> int:
        return int(np.count_nonzero(self.filled == SHORT))

    @property
    def n_rigid(self) -> int:
        return int(np.count_nonzero(self.filled == RIGID))

    def summary(self) -> str:
        return (f"gap fill: {self.n_short} samples interpolated, {self.n_rigid} rigid-filled, "
                f"{int(self.still_missing.sum())} left missing")


def find_gaps(present: np.ndarray) -> list[tuple[int, int]]:
    """Runs of missing frames ``[start, stop)`` of one marker, from its (F,) present mask."""
    missing = ~np.asarray(present, dtype=bool)
    edges = np.diff(np.concatenate([[0], missing.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _interpolate(track: np.ndarray, present: np.ndarray, start: int, stop: int, method: str,
                 context: int) -> np.ndarray:
    """Positions of one marker in frames [start, stop) from the seen samples around the gap."""
    frames = np.arange(start, stop)
    before = np.flatnonzero(present[:start])[-context:]
    after = start + np.flatnonzero(present[start:])[:context] if stop < len(present) else np.zeros(0, int)
    after = after[after >= stop]
    known = np.concatenate([before, after])
    if method == "cubic" and len(known) >= 4:
        return CubicSpline(known, track[known], axis=0, bc_type="natural")(frames)
    a, b = before[-1], after[0]
    alpha = ((frames - a) / (b - a))[:, None]
    return (1.0 - alpha) * track[a] + alpha * track[b]


def _neighbour_order(markers: np.ndarray, reference) -> np.ndarray:
    """(J, J-1) other markers by distance: on the reference if given, else median over frames."""
    if reference is not None:
        points = np.asarray(reference, dtype=np.float64)
        dist = np.linalg.norm(points[:, None] - points[None], axis=2)
    else:
        diff = np.linalg.norm(markers[:, :, None] - markers[:, None], axis=3)  # (F, J, J), NaN where missing
        all_nan = np.all(np.isnan(diff), axis=0)
        diff[:, all_nan] = np.inf
        dist = np.nanmedian(diff, axis=0)
    np.fill_diagonal(dist, np.inf)
    return np.argsort(dist, axis=1, kind="stable")[:, :-1]


def _rigid_from(track_markers: np.ndarray, present: np.ndarray, j: int, anchor: int, frame: int,
                order: np.ndarray, neighbours: int) -> np.ndarray | None:
    """Marker j at ``frame`` carried from ``anchor`` by its neighbours' rigid motion (None: < 3 seen)."""
    seen = order[present[anchor, order] & present[frame, order]][:neighbours]
    if len(seen) < 3:
        return None
    rotation, translation = rigid_fit(track_markers[anchor, seen], track_markers[frame, seen], np.ones(len(seen)))
    return rotation @ track_markers[anchor, j] + translation


def fill_gaps(markers, *, max_short: int = 10, method: str = "cubic", rigid: bool = True,
              max_rigid: int | None = None, neighbours: int = 6, context: int = 8,
              reference=None) -> tuple[np.ndarray, GapReport]:
    """Fill missing marker samples.

    Parameters
    ----------
    markers : (F, J, 3) float array
        NaN = missing.
    max_short : int
        Gaps of at most this many frames, seen on both sides, are interpolated.
    method : {"linear", "cubic"}
    rigid : bool
        Rigid-fill the other gaps (else they stay missing).
    max_rigid : int, optional
        Longest gap rigid-filled (default: any).
    neighbours : int
        Neighbouring markers used for a rigid fill (at least 3 must be seen).
    context : int
        Seen samples on each side of a gap that the cubic spline goes through.
    reference : (J, 3) float array, optional
        Neutral positions defining which markers neighbour which (default: their median distance
        in the take).

    Returns
    -------
    filled : (F, J, 3) float64
    report : GapReport
    """
    if method not in ("linear", "cubic"):
        raise ValueError(f"gap fill method must be 'linear' or 'cubic', got {method!r}")
    markers = np.array(markers, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise ValueError(f"markers must be (frames, markers, 3), got {markers.shape}")
    n_frames, n_markers = markers.shape[:2]
    present = ~missing_markers(markers)
    report = np.zeros((n_frames, n_markers), dtype=np.int8)
    long_gaps = []
    for j in range(n_markers):
        if not present[:, j].any():
            continue
        for start, stop in find_gaps(present[:, j]):
            interior = start > 0 and stop < n_frames
            if interior and stop - start <= max_short:
                markers[start:stop, j] = _interpolate(markers[:, j], present[:, j], start, stop, method,
                                                      max(2, context))
                report[start:stop, j] = SHORT
            else:
                long_gaps.append((j, start, stop))
    if rigid and long_gaps:
        source = markers.copy()  # rigid fills move with neighbours seen (or interpolated), not other fills
        seen = present | (report == SHORT)
        order = _neighbour_order(source, reference)
        for j, start, stop in long_gaps:
            if max_rigid is not None and stop - start > max_rigid:
                continue
            before = start - 1 if start > 0 else None
            after = stop if stop < n_frames else None
            for frame in range(start, stop):
                forward = None if before is None else _rigid_from(source, seen, j, before, frame, order[j], neighbours)
                backward = None if after is None else _rigid_from(source, seen, j, after, frame, order[j], neighbours)
                if forward is not None and backward is not None:
                    alpha = (frame - before) / (after - before)
                    value = (1.0 - alpha) * forward + alpha * backward
                else:
                    value = forward if forward is not None else backward
                if value is not None:
                    markers[frame, j] = value
                    report[frame, j] = RIGID
    return markers, GapReport(filled=report, still_missing=missing_markers(markers))
