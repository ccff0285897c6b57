"""Many takes at once on Ray, one cache per take."""
