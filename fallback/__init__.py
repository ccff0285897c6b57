"""The NumPy oracle (imported as lgi_gpu.fallback): float64, written for clarity.

Imports neither warp nor lgi_gpu.kernels, so it stays independent of what it checks.
"""
