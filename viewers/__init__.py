"""tsmap.viewers."""
