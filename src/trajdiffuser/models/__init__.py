"""Shipped model checkpoints (package data): default/ is what `TrajDiffuser.load()` returns."""
