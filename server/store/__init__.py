"""Persistent state: tables, content-addressed image blobs and the model registry."""
