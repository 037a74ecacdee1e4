"""Small-target detector: CenterNet-style model, tiled inference, georeferencing, services."""
