"""lgi_gpu: facial reconstruction from sparse markers by local geometric indexing."""

from lgi_gpu.core.model import BundleLayout, Dataset, SolveResult

__all__ = ["BundleLayout", "Dataset", "SolveResult"]
__version__ = "0.1.0"
