"""AppConfig: every room's config composed into one tree, loadable from YAML.

Each room owns its config dataclass (TsdfConfig in fusion/, StereoVOConfig in pose/, ...);
this module only composes them, converts to/from plain dicts, and applies CLI overrides.
A YAML file may set any subset of fields; unknown keys are an error naming the key path.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from tsmap.core import ConfigError
from tsmap.core.config import check_literals, choices
from tsmap.core.device import DEVICES, DeviceName


def to_dict(obj) -> dict:
    """A dataclass tree as plain dicts/lists (YAML- and JSON-safe)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


_EXPONENT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _coerce(value, annotation, where: str):
    """Check/convert a YAML value against a field annotation (scalars, optionals, dataclasses)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if origin is typing.Literal:
        allowed = typing.get_args(annotation)
        if value in allowed:
            return value
        raise ConfigError(f"{where}={value!r}: expected one of {', '.join(map(str, allowed))}")
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(annotation, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (inner, *_) = typing.get_args(annotation) or (typing.Any,)
        out = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        # YAML 1.1 (PyYAML) reads an exponent without a decimal point, 6e-4, as a string.
        if isinstance(value, str) and _EXPONENT.fullmatch(value.strip()):
            number = float(value)
            if math.isfinite(number):
                return number
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


RETIRED_KEYS: dict[str, object] = {
    "pose.kiss.registration": "stereo",
    "pose.kiss.source_points": "first",
    "pose.kiss.surfel_support_voxels": 0,
    "pose.kiss.motion_prior_m": None,
    "pose.kiss.motion_prior_deg": None,
    "pose.kiss.kiss_max_points_per_voxel": 20,
    "pose.kiss.kiss_max_iterations": 500,
    "pose.kiss.threads": 1,
}
"""Settings that lost their measurement and were deleted (docs/experiments/), with the value
that means what the code now does. A run folder's config.yaml from before still loads (for
``--resume`` and ``tsmap eval``) when it holds that value; any other is an error."""


def from_dict(cls, data: dict, where: str = ""):
    """Build dataclass ``cls`` from a (partial) dict; missing fields keep their defaults."""
    return merge(cls(), data, where)


def _replaced(obj, changes: dict, where: str):
    """``dataclasses.replace`` whose field errors name their whole key path."""
    try:
        return dataclasses.replace(obj, **changes)
    except ConfigError as exc:
        raise exc.under(where) from None


def _retired(key: str, value) -> bool:
    """True for a retired setting at the value the code keeps; ConfigError at another."""
    if key not in RETIRED_KEYS:
        return False
    if value == RETIRED_KEYS[key]:
        return True
    raise ConfigError(f"{key}={value!r}: this setting was retired; only "
                      f"{RETIRED_KEYS[key]!r} remains (see docs/experiments/)")


def merge(obj, data: dict, where: str = ""):
    """A copy of dataclass ``obj`` with the fields in ``data`` replaced (recursively)."""
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    kwargs = {}
    for key, value in data.items():
        sub = f"{where}.{key}" if where else key
        if key not in names:
            if _retired(sub, value):
                continue
            raise ConfigError(f"unknown config key {sub} (known: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            kwargs[key] = merge(current, value, sub)
        else:
            kwargs[key] = _coerce(value, hints[key], sub)
    return _replaced(obj, kwargs, where)


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict:
    """``--set section.key=value`` items as a nested dict; each value is read as YAML
    (``0.05``, ``true``, ``null``, ``[1, 2]``, ``kiss``)."""
    import yaml

    out: dict = {}
    for item in items:
        key, sep, text = str(item).partition("=")
        parts = key.strip().split(".")
        if not sep or not all(parts):
            raise ConfigError(f"--set {item!r}: expected section.key=value "
                              "(e.g. --set tsdf.voxel_size=0.05)")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML") from None
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {part} is set to a value elsewhere")
        if isinstance(node.get(parts[-1]), dict):
            raise ConfigError(f"--set {item!r}: {key.strip()} is a section; set its keys")
        node[parts[-1]] = value
    return out


def apply_overrides(cfg, items: list[str] | tuple[str, ...] | None):
    """``cfg`` (any config dataclass tree) with the ``--set`` items applied."""
    return merge(cfg, parse_overrides(items)) if items else cfg


def load_yaml(path: Path) -> dict:
    """Read a YAML mapping; errors name the file."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        mark = exc.problem_mark if isinstance(exc, yaml.MarkedYAMLError) else None
        line = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{line}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config sections at the top level")
    return data


# ----------------------------------------------------------------------- the composed tree
# Room configs are imported at module level: this module is only imported by commands that
# run the pipeline, never for --help.
from tsmap.app.datasets.bag import BagConfig  # noqa: E402
from tsmap.app.datasets.synthetic import SyntheticConfig  # noqa: E402
from tsmap.app.lidar import LidarEvalConfig  # noqa: E402
from tsmap.depth.adapt import AdaptConfig  # noqa: E402
from tsmap.depth.estimator import EstimatorConfig  # noqa: E402
from tsmap.depth.sgbm import SgbmConfig  # noqa: E402
from tsmap.fusion.tsdf import TsdfConfig  # noqa: E402
from tsmap.pose.combined import VoKissConfig  # noqa: E402
from tsmap.pose.kiss import KissIcpConfig  # noqa: E402
from tsmap.pose.loop.closer import LOOP_MODES, LoopConfig  # noqa: E402
from tsmap.pose.stereo_vo import StereoVOConfig  # noqa: E402
from tsmap.viewers.rerun_viewer import RerunConfig  # noqa: E402

DepthMethod = Literal["auto", "temporalstereo", "sgbm", "gt"]
ViewerKind = Literal["none", "save", "spawn", "connect", "serve"]
PRECISIONS = ("auto", "fp32", "bf16")
"""What ``--precision`` offers (the network config also takes fp16, for CUDA)."""


def _demo_synthetic() -> SyntheticConfig:
    # The embedded demo: a street drive short enough to map in well under 3 minutes here.
    return SyntheticConfig(scene="street", frames=40, seed=0)


def _run_tsdf() -> TsdfConfig:
    # Runs roll by default (radius derived from the calibration): the grid stays the size of
    # the neighbourhood and the rolled-out surface streams into the run folder, so a drive of
    # any length maps in bounded memory and the exported map still holds the whole route.
    return TsdfConfig(rolling_radius_m=0.0)


@dataclass
class SourceConfig:
    """Where the frames come from."""

    # --- user settings
    path: str = "synthetic"
    """Dataset folder, KITTI raw drive name, or 'synthetic'."""
    start: int = 0
    """First frame (position in the sequence)."""
    frames: int | None = None
    """How many frames (None: to the end)."""
    data_roots: list[str] = field(default_factory=list)
    """Folders searched for KITTI raw drive names (plus TSMAP_DATA)."""
    camera: Literal["auto", "color", "gray"] = "auto"
    """KITTI: 'color' (image_02/03), 'gray' (image_00/01) or 'auto' (colour when present)."""
    synthetic: SyntheticConfig = field(default_factory=_demo_synthetic)
    """The synthetic world used when path is 'synthetic'."""
    bag: BagConfig = field(default_factory=BagConfig)
    """Which topics, pairing and calibration a ROS bag or MCAP source uses."""

    def __post_init__(self) -> None:
        check_literals(self)
        if self.start < 0:
            raise ConfigError.field("start", self.start, "a frame position >= 0")
        if self.frames is not None and self.frames <= 0:
            raise ConfigError.field("frames", self.frames, "a positive number of frames")


@dataclass
class DepthConfig:
    """Which depth estimator runs and how."""

    # --- user settings
    method: DepthMethod = "auto"
    """temporalstereo | sgbm | gt | auto (temporalstereo when weights are given, else sgbm;
    the bundled weights do not count)."""
    weights: str | None = None
    """TemporalStereo weights: a tsmap checkpoint or the authors' Lightning .ckpt."""
    disparity_offset_px: float | None = None
    """Added to every estimated disparity (SGBM, TemporalStereo; never to ``gt``) before pose,
    fusion, viewer and files see it. null: the pose source's running estimate of the pair's
    offset where it makes one (``vo`` and ``vo+kiss``: StereoVO's bundle adjustment;
    ``kiss``: its own estimate from the depth), 0 elsewhere; a number: that offset, fixed."""
    network: EstimatorConfig = field(default_factory=EstimatorConfig)
    """TemporalStereo estimator settings (network size, mode, device, precision)."""
    sgbm: SgbmConfig = field(default_factory=SgbmConfig)
    """OpenCV SGBM settings."""
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    """Online self-supervised adaptation of TemporalStereo while mapping (``--adapt``)."""

    def __post_init__(self) -> None:
        check_literals(self)
        off = self.disparity_offset_px
        if off is not None and not (isinstance(off, int | float) and math.isfinite(off)
                                    and abs(off) <= 16):
            raise ConfigError.field("disparity_offset_px", off, "null (the pose source's "
                                    "estimate) or a number of pixels within +-16")


@dataclass
class PoseStageConfig:
    """Which pose source runs and its settings."""

    # --- user settings
    source: str = "vo"
    """vo | kiss | vo+kiss | gt | identity | file:PATH"""
    vo: StereoVOConfig = field(default_factory=StereoVOConfig)
    """Stereo visual odometry."""
    kiss: KissIcpConfig = field(default_factory=KissIcpConfig)
    """KISS-ICP on back-projected depth."""
    combined: VoKissConfig = field(default_factory=VoKissConfig)
    """vo+kiss fallback rules."""

    def __post_init__(self) -> None:
        from tsmap.pose import POSE_SPECS

        if not (self.source in POSE_SPECS or self.source.startswith("file:")):
            raise ConfigError.field("source", self.source, "one of " + ", ".join(POSE_SPECS))


@dataclass
class ViewerConfig:
    """Live view."""

    # --- user settings
    kind: ViewerKind = "none"
    """none | save (recording.rrd) | spawn | connect | serve"""
    rerun: RerunConfig = field(default_factory=RerunConfig)
    """Rerun settings (URL, ports, image scale, map cadence)."""

    def __post_init__(self) -> None:
        check_literals(self)


@dataclass
class PipelineConfig:
    """The per-frame loop."""

    # --- user settings
    fuse: Literal["every", "keyframes"] = "every"
    """every | keyframes: which frames are integrated into the TSDF."""
    save_disparity: bool = False
    """Write disparity/NNNNNN.png (uint16, x256)."""
    checkpoint_every: int = 25
    """Save poses, timings and the TSDF every N frames so a crash loses little."""
    device: DeviceName = "auto"
    """auto | cpu | cuda for the network and the TSDF."""

    # --- advanced
    keyframe_translation_m: float = 0.1
    """Keyframe fusion: minimum translation since the last keyframe."""
    keyframe_rotation_deg: float = 15.0
    """Keyframe fusion: minimum rotation since the last keyframe."""
    fuse_invalid_poses: bool = False
    """Integrate frames whose pose estimate is flagged invalid (they can smear the map)."""
    fuse_confidence: bool = True
    """Scale each pixel's TSDF weight by the depth estimator's per-pixel confidence (SGBM's
    disparity spread, the network's top-2 split) when it gives one."""
    mask_dynamic: bool = True
    """Leave ground-truth dynamic pixels out of the map when the source provides them."""
    fuse_delay_frames: int = 10
    """While the pair's disparity offset is the pose source's running estimate
    (``depth.disparity_offset_px`` null), a frame's depth waits this many frames and is fused
    with the estimate reached by then (each checkpoint fuses what waits). The estimate needs
    the motion after a frame: on KITTI 0009 it starts at 0 px and settles only some frames
    later, and the first frames' depth went into the map too far
    (docs/experiments/map-accuracy.md). 0: at once."""
    eval_samples: int = 3
    """Frames kept for the disparity/error strip of the report."""
    overlap_depth: bool = True
    """Make the next frames' depth in worker threads while this one is posed, fused and
    written, where the estimator has no temporal state (SGBM, ground truth). The run's
    poses, map and files are the same either way; each frame's ``total`` time is then its
    wall time on the main thread, less than the sum of its stages."""

    def __post_init__(self) -> None:
        check_literals(self)
        delay = self.fuse_delay_frames
        if not (isinstance(delay, int) and not isinstance(delay, bool) and 0 <= delay <= 1000):
            raise ConfigError.field("fuse_delay_frames", delay,
                                    "an integer number of frames from 0 to 1000")
        for name, value in (("keyframe_translation_m", self.keyframe_translation_m),
                            ("keyframe_rotation_deg", self.keyframe_rotation_deg)):
            if not value >= 0:
                raise ConfigError.field(name, value, ">= 0")
        for name, value in (("checkpoint_every", self.checkpoint_every),
                            ("eval_samples", self.eval_samples)):
            if value < 0:
                raise ConfigError.field(name, value, "an integer >= 0")


@dataclass
class EvalConfig:
    """What the evaluation at the end of a run (and ``tsmap eval``) measures."""

    # --- user settings
    lidar: LidarEvalConfig = field(default_factory=LidarEvalConfig)
    """The map and trajectory against the source's LiDAR scans, where it has them."""


@dataclass
class AppConfig:
    """Everything a run needs; written resolved to <run>/config.yaml."""

    # --- user settings
    source: SourceConfig = field(default_factory=SourceConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    pose: PoseStageConfig = field(default_factory=PoseStageConfig)
    tsdf: TsdfConfig = field(default_factory=_run_tsdf)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(to_dict(self), sort_keys=False)

    @classmethod
    def from_yaml_file(cls, path: Path) -> AppConfig:
        return from_dict(cls, load_yaml(path))


def _choice(value: str, valid: tuple[str, ...], flag: str) -> str:
    if value not in valid:
        raise ConfigError(f"{flag} {value!r} is not valid; expected one of {', '.join(valid)}")
    return value


def build_run_config(*, source: str, frames: int | None, start: int, pose: str, depth: str,
                     weights: Path | None, mode: str, viewer: str, viewer_url: str | None,
                     voxel: float | None, max_depth: float | None, save_disparity: bool,
                     device: str, config_file: Path | None,
                     data_roots: list[str] | None, precision: str = "auto",
                     adapt: bool = False, overrides: list[str] | None = None,
                     left_topic: str | None = None,
                     right_topic: str | None = None, loop: str = "auto") -> AppConfig:
    """AppConfig from defaults, then the YAML file, then the flags, then ``--set``'s
    ``section.key=value`` items (each later one wins)."""
    cfg = AppConfig.from_yaml_file(config_file) if config_file is not None else AppConfig()
    _choice(depth, choices(DepthConfig, "method"), "--depth")
    _choice(mode, choices(EstimatorConfig, "mode"), "--mode")
    _choice(viewer, choices(ViewerConfig, "kind"), "--viewer")
    _choice(device, DEVICES, "--device")
    _choice(precision, PRECISIONS, "--precision")
    _choice(loop, LOOP_MODES, "--loop")
    from tsmap.pose import POSE_SPECS

    if not (pose in POSE_SPECS or pose.startswith("file:")):
        raise ConfigError(f"--pose {pose!r} is not valid; expected one of {', '.join(POSE_SPECS)}")
    if frames is not None and frames <= 0:
        raise ConfigError(f"--frames {frames} must be a positive number of frames")
    if voxel is not None and not (0.005 <= voxel <= 5.0):
        raise ConfigError(f"--voxel {voxel} is outside the sensible range 0.005..5 m")
    if max_depth is not None and max_depth <= 0:
        raise ConfigError(f"--max-depth {max_depth} must be positive (metres)")
    if weights is not None and not Path(weights).is_file():
        from tsmap.core import WeightsError

        raise WeightsError(f"{weights}: weights file not found")

    cfg.source.path = str(source)
    cfg.source.start = start
    if frames is not None:
        cfg.source.frames = frames
    if data_roots:
        cfg.source.data_roots = list(data_roots)
    if left_topic or right_topic:
        cfg.source.bag = dataclasses.replace(
            cfg.source.bag, left_topic=left_topic or cfg.source.bag.left_topic,
            right_topic=right_topic or cfg.source.bag.right_topic)
    cfg.pose.source = pose
    if depth != "auto" or config_file is None:
        cfg.depth.method = depth
    if weights is not None:
        cfg.depth.weights = str(Path(weights).resolve())
        if cfg.depth.method == "auto":
            cfg.depth.method = "temporalstereo"
    cfg.depth.network = dataclasses.replace(cfg.depth.network, mode=mode)
    if adapt:
        cfg.depth.adapt = dataclasses.replace(cfg.depth.adapt, enabled=True)
    if cfg.depth.adapt.enabled:
        if cfg.depth.method == "auto":
            cfg.depth.method = "temporalstereo"  # --adapt adapts the network
        elif cfg.depth.method != "temporalstereo":
            raise ConfigError(f"--adapt adapts TemporalStereo; --depth {cfg.depth.method} has "
                              "no network to adapt (use --depth temporalstereo or auto)")
    if precision != "auto" or config_file is None:
        cfg.depth.network = dataclasses.replace(cfg.depth.network, precision=precision)
    if viewer != "none" or config_file is None:
        cfg.viewer.kind = viewer
    if viewer_url is not None:
        cfg.viewer.rerun = dataclasses.replace(cfg.viewer.rerun, url=viewer_url)
    if voxel is not None:
        cfg.tsdf = dataclasses.replace(cfg.tsdf, voxel_size=float(voxel))
    if max_depth is not None:
        cfg.tsdf = dataclasses.replace(cfg.tsdf, depth_max=float(max_depth))
        cfg.pose.kiss = dataclasses.replace(cfg.pose.kiss, max_depth_m=float(max_depth))
    cfg.pipeline.save_disparity = save_disparity or cfg.pipeline.save_disparity
    if loop != "auto" or config_file is None:
        cfg.loop = dataclasses.replace(cfg.loop, mode=loop)
    cfg.pipeline.device = device
    return apply_overrides(cfg, overrides)
