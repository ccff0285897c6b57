"""What an index is built from: the embedded ICT face, OBJ-folder datasets, marker layouts."""
