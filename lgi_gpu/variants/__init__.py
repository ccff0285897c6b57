"""Index sets beyond the plain one: jaw skinning, tagged clouds, temporal smoothing, RBF blends."""
