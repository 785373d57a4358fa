"""tsmap.app: files, flags and loops: datasets, config, pipeline, run folders, CLI."""
