"""Ground control station: probability field, sensing, HEDAC control and its service."""
