"""Natural-neighbour stitching weights: exact, or rasterised in UV by GL or OpenCL."""
