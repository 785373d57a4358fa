"""tsmap.pose."""
