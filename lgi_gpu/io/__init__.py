"""Files in and out: marker takes, result exports, NPZ archives, atomic writes."""
