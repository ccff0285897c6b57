"""Embedded data: the ICT face and ARKit takes (see the LICENSE files beside them)."""
