"""Open any supported stereo source: a folder (layout detected), a KITTI drive name, ``synthetic``.

``open_sequence`` picks the loader; ``describe`` renders what ``tsmap info`` prints.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from tsmap.core import ConfigError, SourceError

from .bag import BagConfig, BagSequence
from .base import SequenceInfo, StereoSequence
from .euroc import EurocConfig, EurocSequence, mav_folder
from .generic import GenericConfig, GenericSequence
from .kitti_odometry import KittiOdometryConfig, KittiOdometrySequence
from .kitti_raw import DRIVE_NAME, KittiRawConfig, KittiRawSequence
from .sceneflow import SceneFlowConfig, SceneFlowSequence, pass_dir_index
from .tartanair import TartanAirConfig, TartanAirSequence
from .video import VIDEO_SUFFIXES, VideoConfig, VideoSequence, is_video_folder

LAYOUTS = {
    "kitti_raw": (KittiRawSequence, KittiRawConfig,
                  "…_drive_NNNN_sync with image_02/ and ../calib_cam_to_cam.txt"),
    "kitti_odometry": (KittiOdometrySequence, KittiOdometryConfig,
                       "calib.txt + image_2/ or image_0/"),
    "tartanair": (TartanAirSequence, TartanAirConfig, "image_left/ + image_right/"),
    "sceneflow": (SceneFlowSequence, SceneFlowConfig,
                  "left/ + right/ below frames_cleanpass/ or frames_finalpass/"),
    "generic": (GenericSequence, GenericConfig, "left/ + right/ + calib.yaml"),
    "bag": (BagSequence, BagConfig, "a ROS 1 .bag, a ROS 2 bag folder with metadata.yaml, "
            "or an .mcap file"),
    "euroc": (EurocSequence, EurocConfig, "mav0/cam0/ + mav0/cam1/ with data.csv, sensor.yaml"),
    "stereo_video": (VideoSequence, VideoConfig,
                     "calib.yaml + video.mp4 (side by side) or left.mp4 + right.mp4"),
}
"""Layout name -> (loader class, its config dataclass, what the folder must look like)."""

DATA_ENV = "TSMAP_DATA"
"""Environment variable with colon-separated data roots for drive-name lookup."""

_SYNTHETIC_NAME = "synthetic"


def detect_layout(path: Path) -> str | None:
    """The layout name of a folder, or None when it matches none of :data:`LAYOUTS`."""
    path = Path(path)
    if not path.is_dir():
        return None
    has = lambda name: (path / name).is_dir()  # noqa: E731 - a one-line local helper
    if (path / "metadata.yaml").is_file():
        return "bag"  # a ROS 2 bag folder
    if DRIVE_NAME.match(path.name) or (
        (has("image_02") or has("image_00")) and (path.parent / "calib_cam_to_cam.txt").is_file()
    ):
        return "kitti_raw"
    if (path / "calib.txt").is_file() and (has("image_2") or has("image_0")):
        return "kitti_odometry"
    if path.parent.name == "sequences" and path.name.isdigit() and (has("image_2")
                                                                    or has("image_0")):
        return "kitti_odometry"
    if has("image_left") and has("image_right"):
        return "tartanair"
    # SceneFlow folders also have left/ and right/: their pass folder above tells them apart.
    if has("left") and has("right") and pass_dir_index(path) is not None:
        return "sceneflow"
    if has("left") and has("right"):
        return "generic"
    if mav_folder(path) is not None:
        return "euroc"
    if is_video_folder(path):
        return "stereo_video"
    return None


def _drives_inside(path: Path) -> list[Path]:
    """KITTI raw drive folders one or two levels below ``path`` (``<date>/<drive>_sync``)."""
    found = []
    for pattern in ("*_drive_*_sync", "*/*_drive_*_sync"):
        found += [p for p in sorted(path.glob(pattern)) if p.is_dir() and DRIVE_NAME.match(p.name)]
    return found


def _unknown_layout(path: Path) -> SourceError:
    tried = ", ".join(f"{name} ({spec[2]})" for name, spec in LAYOUTS.items())
    return SourceError(f"{path}: not a known stereo layout; tried {tried}")


def _data_roots(data_roots: list[Path] | None) -> list[Path]:
    """The roots given, then those of TSMAP_DATA, each once."""
    env = [Path(r) for r in os.environ.get(DATA_ENV, "").split(":") if r.strip()]
    out: list[Path] = []
    for r in [Path(r) for r in data_roots or []] + env:
        if r not in out:
            out.append(r)
    return out


def find_drive(name: str, data_roots: list[Path] | None = None) -> Path:
    """The folder of KITTI raw drive ``name`` (with or without ``_sync``) under the data roots.

    Looks for ``<root>/<date>/<name>_sync`` and ``<root>/kitti_raw/<date>/<name>_sync`` in the
    roots given, then in those of the ``TSMAP_DATA`` environment variable (colon-separated).
    """
    m = DRIVE_NAME.match(name)
    if not m:
        raise SourceError(f"{name}: not a KITTI raw drive name (YYYY_MM_DD_drive_NNNN[_sync])")
    date, drive = m.group(1), f"{m.group(1)}_drive_{m.group(2)}_sync"
    roots = _data_roots(data_roots)
    if not roots:
        raise SourceError(
            f"{name}: looks like a KITTI raw drive name but no data roots are set "
            f"(give --data-root or set {DATA_ENV}=DIR[:DIR...])"
        )
    for root in roots:
        for candidate in (root / date / drive, root / "kitti_raw" / date / drive):
            if candidate.is_dir():
                return candidate
    searched = ", ".join(str(r) for r in roots)
    raise SourceError(
        f"{name}: KITTI raw drive not found as <root>/{date}/{drive} or "
        f"<root>/kitti_raw/{date}/{drive} under the data roots {searched}"
    )


def _config_fields(config_cls) -> set[str]:
    return {f.name for f in dataclasses.fields(config_cls)}


def _known_options() -> set[str]:
    known = {"config", "synthetic"}
    for _, cfg, _ in LAYOUTS.values():
        known |= _config_fields(cfg)
    try:
        from .synthetic import SyntheticConfig

        known |= _config_fields(SyntheticConfig)
    except ImportError:
        pass
    return known


def _check_options(options: dict) -> None:
    unknown = sorted(set(options) - _known_options())
    if unknown:
        raise ConfigError(
            f"unknown dataset option(s) {', '.join(unknown)}; known: "
            f"{', '.join(sorted(_known_options() - {'config'}))}"
        )


def _open_synthetic(options: dict) -> StereoSequence:
    from . import synthetic

    overrides = dict(options.get("synthetic") or {})
    fields = _config_fields(synthetic.SyntheticConfig)
    overrides.update({k: v for k, v in options.items() if k in fields})
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ConfigError(f"synthetic: unknown option(s) {', '.join(bad)}; known: "
                          f"{', '.join(sorted(fields))}")
    try:
        return synthetic.make_synthetic(options.get("config"), **overrides)
    except ConfigError as exc:
        # the config names the field; here it sits under the synthetic options
        raise exc.under("synthetic") from None


def _open_layout(layout: str, path: Path, options: dict) -> StereoSequence:
    loader, cfg_cls, _ = LAYOUTS[layout]
    config = options.get("config")
    if config is not None and not isinstance(config, cfg_cls):
        raise ConfigError(
            f"{path}: is a {layout} source but the config given is a "
            f"{type(config).__name__}, expected {cfg_cls.__name__}"
        )
    fields = _config_fields(cfg_cls)
    overrides = {k: v for k, v in options.items() if k in fields}
    config = dataclasses.replace(config or cfg_cls(), **overrides)
    return loader(path, config)


def open_sequence(source: str | Path, data_roots: list[Path] | None = None,
                  **options) -> StereoSequence:
    """Open ``source``: ``"synthetic"``, an existing folder, or a KITTI raw drive name.

    ``options`` are fields of the chosen loader's config (``camera="gray"``, ``fps=...``),
    ``config=`` a ready config object of that loader, or ``synthetic={...}`` overrides of
    the synthetic world; fields of other loaders' configs are ignored, unknown names raise
    ConfigError.
    """
    _check_options(options)
    text = str(source)
    if text == _SYNTHETIC_NAME and not Path(text).exists():
        return _open_synthetic(options)
    path = Path(source).expanduser()
    if path.exists():
        if not path.is_dir():
            from .bag_reader import bag_path

            if bag_path(path) is not None:
                return _open_layout("bag", path, options)
            if path.suffix.lower() in VIDEO_SUFFIXES:
                raise SourceError(f"{path}: is a video file; expected the folder holding it "
                                  "(named video, left or right) and its calib.yaml")
            raise SourceError(f"{path}: is a file; expected a dataset folder, a ROS 1 .bag, an "
                              ".mcap file, a KITTI raw drive name or 'synthetic'")
        layout = detect_layout(path)
        if layout is None:
            drives = _drives_inside(path)
            if len(drives) == 1:
                return _open_layout("kitti_raw", drives[0], options)
            if len(drives) > 1:
                names = ", ".join(str(d.relative_to(path)) for d in drives[:5])
                raise SourceError(f"{path}: holds {len(drives)} KITTI raw drives ({names}"
                                  f"{', ...' if len(drives) > 5 else ''}); pass one of them")
            raise _unknown_layout(path)
        return _open_layout(layout, path, options)
    if DRIVE_NAME.match(text):
        return _open_layout("kitti_raw", find_drive(text, data_roots), options)
    raise SourceError(f"{path}: no such file or folder")


# ------------------------------------------------------------------------------ describe


def _frame_list(frames: list[int], limit: int = 12) -> str:
    if len(frames) <= limit:
        return ", ".join(str(f) for f in frames)
    head = ", ".join(str(f) for f in frames[: limit - 2])
    return f"{head}, ..., {frames[-1]}"


def _extra_lines(info: SequenceInfo) -> list[tuple[str, str]]:
    out = []
    for key, value in info.extras.items():
        if key == "oxts_path_length_m":
            out.append(("OXTS path", f"{value:.1f} m over the {info.frames} frames"))
        elif key == "gt_path_length_m":
            out.append(("GT path", f"{value:.1f} m over the {info.frames} frames"))
        elif key == "velodyne_frames":
            out.append(("Velodyne scans", str(value)))
        elif key == "oxts_missing_packets":
            out.append(("OXTS", f"{value} packets missing for these frames: no GT poses"))
        elif isinstance(value, float):
            out.append((key, f"{value:.4g}"))
        else:
            out.append((key, str(value)))
    return out


def describe(seq: StereoSequence | SequenceInfo) -> str:
    """The text ``tsmap info`` prints for a sequence (or its SequenceInfo)."""
    info = seq if isinstance(seq, SequenceInfo) else seq.info()
    c = info.calib
    gt_disp = (f"{len(info.gt_disparity_frames)} frames ({_frame_list(info.gt_disparity_frames)})"
               if info.gt_disparity_frames else "none")
    rows = [
        ("format", info.format),
        ("path", info.path),
        ("frames", str(info.frames)),
        ("size", f"{info.width}x{info.height}"),
        ("intrinsics", f"fx {c.fx:.4f}  fy {c.fy:.4f}  cx {c.cx:.4f}  cy {c.cy:.4f}"),
        ("baseline", f"{c.baseline_m:.4f} m"),
        ("GT poses", "yes" if info.gt_poses else "no"),
        ("GT disparity", gt_disp),
        ("duration", f"{info.duration_s:.2f} s"),
        *_extra_lines(info),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)
