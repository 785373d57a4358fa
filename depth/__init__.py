"""tsmap.depth."""
