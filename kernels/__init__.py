"""Warp kernels of the solve (imported as lgi_gpu.kernels)."""
