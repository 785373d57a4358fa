"""tsmap.fusion."""
