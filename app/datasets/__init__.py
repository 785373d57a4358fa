"""tsmap.app.datasets."""
