"""Edges: measurement files and model files. Only this layer (and the CLI) touches the disk."""
