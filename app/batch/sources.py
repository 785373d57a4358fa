"""The drives of a batch: folders, drive names, 'synthetic', and list files naming them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tsmap.core import ConfigError, SourceError


@dataclass
class Drive:
    """One source of the batch: its run folder name and what ``tsmap run`` is given."""

    name: str
    source: str


def _looks_like_drive_name(text: str) -> bool:
    from ..datasets.detect import DRIVE_NAME

    return bool(DRIVE_NAME.match(text))


def _list_file_entries(path: Path) -> list[tuple[str, str]]:
    """(source, ``FILE:LINE``) of every source a list file names, one a line; blank lines
    and ``#`` comments skipped. Relative paths are relative to the list file's folder."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"{path}: cannot read the list of sources ({exc})") from None
    out = []
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        candidate = Path(text).expanduser()
        if not candidate.is_absolute() and (path.parent / candidate).exists():
            candidate = path.parent / candidate
        out.append((str(candidate) if candidate.exists() else text, f"{path}:{number}"))
    if not out:
        raise SourceError(f"{path}: the list of sources is empty")
    return out


def collect_drives(items: list[str]) -> list[Drive]:
    """The drives of SOURCES: folders, bag files, drive names, 'synthetic', or list files
    naming them.

    Raises a TsmapError (one line, exit 2) for no sources or a source that is neither an
    existing folder, a list file, a KITTI raw drive name nor 'synthetic' (one that a list
    file names is given with the file and line). Whether a folder holds a readable drive is
    each drive's own business (a failed drive, not a failed batch). Names are the folders'
    names; a repeated name gets ``-2``, ``-3``, ... in listing order.
    """
    if not items:
        raise ConfigError("no sources given: name dataset folders, drive names or list files")
    sources: list[tuple[str, str | None]] = []
    from tsmap.app.datasets.bag_reader import bag_path

    for item in items:
        path = Path(item).expanduser()
        if path.is_file() and bag_path(path) is None:
            sources += _list_file_entries(path)
        else:
            sources.append((item, None))
    drives: list[Drive] = []
    used: set[str] = set()
    for text, where in sources:
        path = Path(text).expanduser()
        at = f"{where}: " if where else ""
        if path.is_dir():
            source, name = str(path.resolve()), path.resolve().name
        elif path.is_file() and bag_path(path) is not None:  # a ROS 1 bag or an MCAP file
            source, name = str(path.resolve()), path.stem
        elif text == "synthetic" or _looks_like_drive_name(text):
            source, name = text, text
        elif path.is_file():
            raise SourceError(f"{at}{path}: a list file may not name another list file")
        else:
            raise SourceError(f"{at}{text}: no such folder, list file or KITTI raw drive name")
        unique, n = name, 1
        while unique in used:
            n += 1
            unique = f"{name}-{n}"
        used.add(unique)
        drives.append(Drive(unique, source))
    return drives
