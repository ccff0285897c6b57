"""Backends: the same solve stages, computed by the NumPy oracle or by Warp kernels.

Every backend exposes the stage functions of :mod:`lgi_gpu.fallback.solve` with the same
signatures, so :func:`lgi_gpu.pipeline.solve` runs one code path whatever computes it.
"""

from __future__ import annotations

from types import SimpleNamespace

from lgi_gpu.fallback import local_fit, temporal
from lgi_gpu.fallback import solve as oracle

BACKENDS = ("numpy", "warp-cpu", "warp-cuda", "auto")
STAGES = ("project_to_span", "containing_simplices", "project_outside", "reproduced_points",
          "neighbour_fit_costs", "choose_over_time", "blend_vertices")
FIT_STAGES = ("global_coefficients", "local_coefficients", "blend_fit")
FILTER_STAGES = ("chain_log_likelihood", "smooth_chains")


def warp_available(device: str) -> bool:
    """Whether Warp imports and has ``device`` ("cpu" or "cuda")."""
    try:
        import warp as wp
    except ImportError:
        return False
    from lgi_gpu.kernels.stages import quiet_warp

    quiet_warp()
    wp.init()
    if device == "cuda":
        return wp.is_cuda_available()
    return wp.is_cpu_available()


def get_backend(name: str):
    """The stage functions of backend ``name``.

    "auto" picks warp-cuda when a CUDA device is present, else the NumPy oracle (faster than
    Warp's single-threaded CPU backend).
    """
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    if name == "auto":
        name = "warp-cuda" if warp_available("cuda") else "numpy"
    if name == "numpy":
        stages = {stage: getattr(oracle, stage) for stage in STAGES}
        stages.update({stage: getattr(local_fit, stage) for stage in FIT_STAGES})
        stages.update({stage: getattr(temporal, stage) for stage in FILTER_STAGES})
        return SimpleNamespace(name="numpy", **stages)
    device = name.split("-", 1)[1]
    if not warp_available(device):
        raise ValueError(f"backend {name!r} is not available here: Warp found no {device} device")
    from lgi_gpu.kernels import stages as warp_stages

    return warp_stages.make_backend(device)
