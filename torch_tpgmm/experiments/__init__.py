"""Experiments of the thesis (each submodule is imported on its own; nothing heavy here)."""
