"""The TemporalStereo contract: its config, its explicit temporal state and its outputs.

Plain dataclasses with no torch import at module level, so configs can be read, validated and
written (YAML, checkpoints) by code that never builds the network.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any, Literal

from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover - typing only
    import torch


@dataclass
class TemporalStereoConfig:
    """Architecture and behaviour of a TemporalStereo network.

    ``full()`` is the released architecture (its checkpoints load strictly into it);
    ``small()`` and ``tiny()`` keep the structure with a narrower, shallower trunk and
    narrower FPN/aggregation, for CPU work and tests. Fields marked "(ablation)" change what
    the network computes; those that change tensor shapes make checkpoints incompatible.
    """

    trunk: str = "efficientnetv2_rw_s"
    """timm model name of the feature trunk (only its conv_stem, bn1 and blocks are used)."""
    trunk_channel_multiplier: float = 1.0
    """timm channel multiplier of the trunk (1.0 = the released model)."""
    trunk_depth_multiplier: float = 1.0
    """timm depth multiplier of the trunk (1.0 = the released model)."""
    fpn_channels: tuple[int, int, int, int] = (64, 128, 256, 320)
    """FPN output widths at H/4, H/8, H/16 and H/32 (the H/32 one is conv32's)."""
    unet_channels: int = 32
    """Width of the precise stage's RGB UNet (its H/4 output has fpn_channels[0] channels)."""
    coarse_channels: int = 32
    """3D aggregation width C of the coarse stage (H/16)."""
    fine_channels: int = 16
    """3D aggregation width C of the fine stage (H/8)."""
    precise_channels: int = 8
    """3D aggregation width C of the precise stage (H/4)."""
    max_disp: int = 192
    """Largest disparity (input px) the coarse stage covers: max_disp / 16 candidates."""
    offsets: tuple[float, ...] = (-4.0, -1.0, 0.0, 1.0, 4.0)
    """Fixed candidate offsets (stage px) around the upsampled disparity (fine, precise)."""
    candidate_sampling: Literal["fixed", "gaussian"] = "fixed"
    """'fixed' (the public code: ``offsets``) or 'gaussian' (the paper: inverse transform
    sampling of N(d, sampling_sigma) truncated to [d - search_radius, d + search_radius],
    len(offsets) samples at the quantiles (i + 0.5) / n)."""
    sampling_sigma: float = 1.0
    """Standard deviation (stage px) of the 'gaussian' candidate sampling."""
    search_radius: float = 4.0
    """Half-width beta (stage px) of the 'gaussian' candidate sampling."""
    topk: int = 2
    """Candidates kept by the top-k softmax disparity regression."""
    group_channels: int = 8
    """Channels per group of the group-wise cost term."""
    offset_delta: float = 1.0
    """Largest adaptive offset (stage px): offset = tanh(x / 100) * offset_delta."""
    multi_level_cost: bool = True
    """(ablation) Add the 3-level group-wise cost term (changes init3d's input width)."""
    statistical_fusion: bool = True
    """(ablation) Statistical fusion in the coarse and fine stages."""
    adaptive_shifting: bool = True
    """(ablation) Predict per-candidate offsets (the offset head); off = zero offsets."""
    temporal_shift: bool = True
    """(ablation) Residual temporal shift in the trunk's residual InvertedResidual blocks."""
    shift_fraction: float = 0.5
    """Fraction p of a block's input channels taken from the previous frame."""
    local_map: bool = True
    """(ablation) Feed reprojected past disparities (the local map) to the fine stage."""
    local_map_size: int = 3
    """Largest number of local-map entries (a FIFO, newest first)."""
    past_costs: bool = True
    """(ablation) Feed the previous frame's reprojected top-k candidates and costs to stages 1-2."""
    keyframe_translation_m: float = 0.0
    """Local-map keyframe rule: a frame is a keyframe (its disparity enters the local map)
    when it moved more than this (m) from the last keyframe or rotated more than
    keyframe_rotation_deg; a threshold <= 0 is not tested, both <= 0 = every frame (the
    public code's behaviour; the paper uses 0.1 m / 15 deg)."""
    keyframe_rotation_deg: float = 0.0
    """Rotation threshold (degrees) of the keyframe rule (see keyframe_translation_m)."""

    def __post_init__(self) -> None:
        self.fpn_channels = tuple(int(c) for c in self.fpn_channels)  # type: ignore[assignment]
        self.offsets = tuple(float(o) for o in self.offsets)
        check_literals(self)
        if len(self.fpn_channels) != 4:
            raise ConfigError.field("fpn_channels", self.fpn_channels, "4 widths (H/4..H/32)")
        g = self.group_channels
        for i in range(3):
            if self.fpn_channels[i] % g:
                raise ConfigError.field(f"fpn_channels[{i}]", self.fpn_channels[i],
                                        f"a multiple of group_channels={g}")
        if self.max_disp % 16 or self.max_disp < 32:
            raise ConfigError.field("max_disp", self.max_disp, "a multiple of 16, >= 32")
        if self.topk < 1 or len(self.offsets) < self.topk:
            raise ConfigError.field("topk", self.topk, "1 <= topk <= len(offsets)")
        if not 0.0 <= self.shift_fraction < 1.0:
            raise ConfigError.field("shift_fraction", self.shift_fraction, "0 <= p < 1")
        if self.local_map_size < 0:
            raise ConfigError.field("local_map_size", self.local_map_size, ">= 0")

    @property
    def coarse_candidates(self) -> int:
        """Number of integer candidates 0..n-1 of the coarse stage."""
        return self.max_disp // 16

    @classmethod
    def full(cls) -> TemporalStereoConfig:
        """The released architecture (25.83 M parameters)."""
        return cls()

    @classmethod
    def small(cls) -> TemporalStereoConfig:
        """Half-width, half-depth trunk, half-width FPN and aggregation (CPU-friendly)."""
        return cls(trunk_channel_multiplier=0.5, trunk_depth_multiplier=0.5,
                   fpn_channels=(32, 64, 128, 160), unet_channels=16,
                   coarse_channels=16, fine_channels=8, precise_channels=8)

    @classmethod
    def tiny(cls) -> TemporalStereoConfig:
        """Quarter-width, quarter-depth trunk and the narrowest FPN/aggregation (tests)."""
        return cls(trunk_channel_multiplier=0.25, trunk_depth_multiplier=0.25,
                   fpn_channels=(16, 32, 64, 80), unet_channels=8,
                   coarse_channels=8, fine_channels=8, precise_channels=8)

    @classmethod
    def named(cls, name: str) -> TemporalStereoConfig:
        """'full', 'small' or 'tiny'."""
        makers = {"full": cls.full, "small": cls.small, "tiny": cls.tiny}
        if name not in makers:
            raise ConfigError(f"TemporalStereo config {name!r}: expected one of {sorted(makers)}")
        return makers[name]()

    def to_dict(self) -> dict[str, Any]:
        """A plain dict (lists for tuples) for YAML and checkpoints."""
        d = asdict(self)
        d["fpn_channels"] = list(self.fpn_channels)
        d["offsets"] = list(self.offsets)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TemporalStereoConfig:
        """Inverse of to_dict; unknown keys raise ConfigError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"TemporalStereoConfig: unknown field(s) {unknown}")
        return cls(**d)

    def differences(self, other: TemporalStereoConfig) -> list[str]:
        """Names of the fields whose values differ from ``other``'s."""
        a, b = self.to_dict(), other.to_dict()
        return [k for k in a if a[k] != b[k]]


@dataclass
class StageOutput:
    """One stage's matching result at its own resolution (for the losses).

    ``cost`` is a matching cost: lower is better. The network's probability over candidates
    is softmax(-cost) (the cost head's raw output is -cost), top-k uses the k lowest costs.
    """

    cost: torch.Tensor
    """B x D x h x w, lower = better match."""
    offset: torch.Tensor
    """B x D x h x w, adaptive offsets (stage px) added to the candidates."""
    candidates: torch.Tensor
    """B x D x h x w, candidate disparities (stage px), sorted along D."""
    scale: int
    """Downscale factor of this stage w.r.t. the network input (16, 8 or 4)."""


@dataclass
class StereoState:
    """Everything TemporalStereo carries from frame t-1 to frame t (explicit, never hidden).

    An empty ``StereoState()`` behaves exactly like ``state=None`` (single-pair frame). All
    tensors are detached, at the network's input resolution or fractions of it.
    """

    shift_caches: list[torch.Tensor] | None = None
    """Residual temporal shift: per residual InvertedResidual block, the first mc input
    channels of the previous frame (2B x mc x h x w, left and right batched)."""
    prev_disparity: torch.Tensor | None = None
    """B x 1 x H x W final disparity of the previous frame (px, input resolution)."""
    past_candidates: torch.Tensor | None = None
    """B x k x H/8 x W/8: the previous frame's precise top-k candidate + offset values,
    halved to H/8 px (in the previous camera)."""
    past_costs: torch.Tensor | None = None
    """B x k x H/8 x W/8: their raw cost-head scores (higher = better), resized to H/8."""
    local_map: list[torch.Tensor] = field(default_factory=list)
    """Up to local_map_size B x 1 x H/8 x W/8 disparities (H/8 px), newest first, already
    reprojected into the previous frame's camera."""
    prev_is_keyframe: bool = True
    """Whether the previous frame is a keyframe (its disparity enters the local map)."""
    key_from_prev: torch.Tensor | None = None
    """B x 4 x 4: the last keyframe's camera from the previous camera (motion since it)."""
    K: torch.Tensor | None = None
    """B x 3 x 3 intrinsics at the network's input resolution."""
    baseline: torch.Tensor | None = None
    """B baselines (metres)."""
    image_size: tuple[int, int] | None = None
    """(H, W) of the network input the state belongs to."""
    frames: int = 0
    """Frames processed since the state was empty."""

    @property
    def empty(self) -> bool:
        """True when nothing was carried yet (the next frame runs as a single pair)."""
        return self.prev_disparity is None and not self.shift_caches


@dataclass
class StereoOutput:
    """What TemporalStereo.forward returns."""

    disparity: torch.Tensor
    """B x 1 x H x W final disparity (px at input resolution)."""
    state: StereoState
    """The state to pass with the next frame."""
    disparities: list[torch.Tensor] | None = None
    """Training (or ``intermediate=True``): [final, precise, fine, coarse], each B x 1 x H x W."""
    stages: list[StageOutput] | None = None
    """Training (or ``intermediate=True``): [precise, fine, coarse] at their own resolutions."""
