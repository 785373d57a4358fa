"""Opening the source a config names: the one place ``tsmap run`` and ``tsmap eval`` share."""

from __future__ import annotations

from pathlib import Path

__all__ = ["open_source"]


def open_source(cfg):
    """The sequence of ``cfg.source`` (an AppConfig): a folder, a drive name or 'synthetic'."""
    from .datasets.detect import open_sequence

    options = {}
    if cfg.source.path == "synthetic":
        options["config"] = cfg.source.synthetic
    else:
        import dataclasses

        options["camera"] = cfg.source.camera
        options.update(dataclasses.asdict(cfg.source.bag))  # read by a bag source only
    roots = [Path(p) for p in cfg.source.data_roots]
    return open_sequence(cfg.source.path, data_roots=roots, **options)
