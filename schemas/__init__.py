"""Pydantic v2 wire models of the FSD service (a leaf: imports nothing from the project)."""
