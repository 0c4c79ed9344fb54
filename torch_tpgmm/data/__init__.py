"""Data loaders and data sets (each submodule is imported on its own; nothing heavy here)."""
