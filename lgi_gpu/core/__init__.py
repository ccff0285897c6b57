"""The model, the index, the solve driver and its stages, and the backends that run them."""
