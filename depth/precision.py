"""Inference precision of TemporalStereo: fp32 or bf16, and the model preparation both share.

``precision`` is 'auto', 'fp32' or 'bf16' (``--precision``; 'fp16' is accepted on CUDA only).
'auto' is bf16 where the hardware has native bf16 matrix units (a CPU with AMX-BF16 or
AVX512-BF16, a CUDA device that supports bf16) and fp32 everywhere else, because bf16
emulated in software is slower than fp32.

bf16 runs the network under ``torch.autocast``: convolutions in bf16, everything that
decides where a pixel lands in float32 (sampling positions, candidate disparities, top-k,
the softmax regressions, the heads' last convolutions, the temporal reprojection, the
convolutions that read the image; see
depth/blocks.py and depth/warp.py), and at inference the coarse and fine stages whole
(depth/model.py FLOAT32_IN_EVAL): the trunk, the FPN, the precise stage and its RGB UNet,
over 90 % of the MACs, run in bf16.

``prepare_for_inference`` turns a loaded, eval-mode network into the fast form, for either
precision: BatchNorm folded into the preceding convolution (a frozen BatchNorm is an affine
map per channel, so ``bn(conv(x))`` is one conv with scaled weights and a shifted bias),
weights stored channels-last, and with bf16 the convolution weights cast once (autocast
would otherwise cast every weight again on every frame). A prepared model has no BatchNorm
tensors left, so it is marked and ``save_checkpoint`` refuses it: save the model you loaded.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from pathlib import Path

from tsmap.core.errors import ConfigError

PRECISIONS = ("auto", "fp32", "bf16")
"""What ``--precision`` accepts."""
_ALL = (*PRECISIONS, "fp16")

log = logging.getLogger(__name__)

PREPARED_ATTR = "tsmap_inference_precision"
"""Attribute set on a model by ``prepare_for_inference`` (its value: 'fp32' or 'bf16')."""


@functools.lru_cache(maxsize=1)
def cpu_bf16_flags(cpuinfo: str = "/proc/cpuinfo") -> tuple[str, ...]:
    """The native-bf16 CPU features the kernel reports (``amx_bf16``, ``avx512_bf16``)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return ()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            return tuple(f for f in ("amx_bf16", "avx512_bf16") if f in flags)
    return ()


def resolve_precision(precision: str, device) -> str:
    """'fp32', 'bf16' or 'fp16' for ``precision`` on ``device`` (a torch.device or name).

    Raises ConfigError for an unknown name, or for bf16/fp16 where the device cannot run it.
    """
    import torch

    if precision not in _ALL:
        raise ConfigError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    kind = torch.device(device).type
    if precision == "fp16" and kind != "cuda":
        raise ConfigError("precision 'fp16' runs on CUDA only; use bf16 or fp32 on a CPU")
    if precision == "bf16" and kind == "cuda" and not torch.cuda.is_bf16_supported():
        raise ConfigError("precision 'bf16': this CUDA device does not support bf16")
    if precision != "auto":
        return precision
    if kind == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if kind == "cpu":
        return "bf16" if cpu_bf16_flags() else "fp32"
    return "fp32"


def autocast(device, precision: str):
    """The autocast context for a resolved ``precision`` ('fp32' disables autocast)."""
    import torch

    kind = torch.device(device).type
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=kind, dtype=dtype)


# ------------------------------------------------------------------ BatchNorm folding
# timm's EfficientNet blocks: (conv, batchnorm) attribute pairs in forward order.
_TIMM_PAIRS = {
    "InvertedResidual": (("conv_pw", "bn1"), ("conv_dw", "bn2"), ("conv_pwl", "bn3")),
    "EdgeResidual": (("conv_exp", "bn1"), ("conv_pwl", "bn2")),
    "DepthwiseSeparableConv": (("conv_dw", "bn1"), ("conv_pw", "bn2")),
    "ConvBnAct": (("conv", "bn1"),),
}


def _fold_into(conv, bn) -> bool:
    """Fold eval-mode ``bn`` into ``conv``'s weight and bias in place; False if impossible."""
    import torch
    from torch import nn

    if not isinstance(bn, (nn.BatchNorm2d, nn.BatchNorm3d)) or bn.running_var is None:
        return False
    transposed = isinstance(conv, (nn.ConvTranspose2d, nn.ConvTranspose3d))
    if not isinstance(conv, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
        return False
    if transposed and conv.groups != 1:
        return False
    if conv.out_channels != bn.num_features:
        return False
    with torch.no_grad():
        w = conv.weight.double()
        var = bn.running_var.double()
        scale = torch.rsqrt(var + bn.eps)
        if bn.weight is not None:
            scale = scale * bn.weight.double()
        shift = -bn.running_mean.double() * scale
        if bn.bias is not None:
            shift = shift + bn.bias.double()
        shape = [1] * w.dim()
        shape[1 if transposed else 0] = -1
        new_w = w * scale.view(shape)
        bias = conv.bias.double() if conv.bias is not None else torch.zeros_like(scale)
        new_b = bias * scale + shift
        conv.weight.copy_(new_w.to(conv.weight.dtype))
        if conv.bias is None:
            conv.bias = nn.Parameter(new_b.to(conv.weight.dtype), requires_grad=False)
        else:
            conv.bias.copy_(new_b.to(conv.bias.dtype))
    return True


def _after_fold(bn):
    """What replaces a folded BatchNorm: nothing, or timm's activation (BatchNormAct2d)."""
    from torch import nn

    act = getattr(bn, "act", None)
    drop = getattr(bn, "drop", None)
    parts = [m for m in (drop, act) if m is not None and not isinstance(m, nn.Identity)]
    if not parts:
        return nn.Identity()
    return parts[0] if len(parts) == 1 else nn.Sequential(*parts)


def fold_batchnorm(model, folded: list | None = None) -> int:
    """Fold every eval-mode BatchNorm that follows a convolution into it, in place.

    Covers this package's conv layers (a conv owning ``.norm``), nn.Sequential runs of
    conv then BatchNorm, the trunk stem and timm's EfficientNet blocks. Returns how many
    BatchNorm layers are left unfolded (0 for every TemporalStereo config). The model must
    be in eval mode: training uses the batch statistics, which cannot be folded.
    ``folded``, if given, receives (conv name, BatchNorm name, conv had a bias, BatchNorm
    eps) per fold, under the names those modules had (what ``unfolded_state_dict`` needs).
    """
    from torch import nn

    from .blocks import ConvTranspose3dNA, _NormAct

    if model.training:
        raise ValueError("fold_batchnorm needs an eval-mode model (model.eval())")
    names = {id(m): n for n, m in model.named_modules()}

    def fold(conv, bn) -> bool:
        had_bias = getattr(conv, "bias", None) is not None
        if not _fold_into(conv, bn):
            return False
        if folded is not None:
            folded.append((names[id(conv)], names[id(bn)], had_bias, float(bn.eps)))
        return True

    for mod in list(model.modules()):
        if isinstance(mod, (_NormAct, ConvTranspose3dNA)) and mod.norm is not None:
            if fold(mod, mod.norm):
                mod.norm = None
        pairs = list(_TIMM_PAIRS.get(type(mod).__name__, ()))
        if hasattr(mod, "conv_stem") and hasattr(mod, "bn1"):
            pairs.append(("conv_stem", "bn1"))
        for conv_name, bn_name in pairs:
            conv, bn = getattr(mod, conv_name, None), getattr(mod, bn_name, None)
            if conv is not None and bn is not None and fold(conv, bn):
                setattr(mod, bn_name, _after_fold(bn))
        if isinstance(mod, nn.Sequential):
            seq = list(mod._modules)
            for a, b in zip(seq, seq[1:], strict=False):
                conv, bn = mod._modules[a], mod._modules[b]
                if isinstance(bn, (nn.BatchNorm2d, nn.BatchNorm3d)) and fold(conv, bn):
                    mod._modules[b] = nn.Identity()
    return sum(isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)) for m in model.modules())


def refold(prepared, model, folded: list) -> None:
    """Write ``model``'s current weights into ``prepared``, a copy of it that was folded
    (``fold_batchnorm(copy, folded)``) and possibly cast: the folded convolutions get
    their weight and bias folded again from the model's BatchNorm, every other parameter
    is copied (cast to the prepared copy's dtype). In place; no module is rebuilt."""
    import torch

    src = dict(model.named_parameters())
    bufs = dict(model.named_buffers())
    dst = dict(prepared.named_parameters())
    done = set()
    with torch.no_grad():
        for conv, bn, had_bias, eps in folded:
            w = src[f"{conv}.weight"]
            scale = torch.rsqrt(bufs[f"{bn}.running_var"] + eps)
            if f"{bn}.weight" in src:
                scale = scale * src[f"{bn}.weight"]
            shift = -bufs[f"{bn}.running_mean"] * scale
            if f"{bn}.bias" in src:
                shift = shift + src[f"{bn}.bias"]
            shape = [1] * w.dim()
            shape[1 if _is_transposed(prepared, conv) else 0] = -1
            dst[f"{conv}.weight"].copy_(w * scale.view(shape))
            bias = src[f"{conv}.bias"] * scale + shift if had_bias else shift
            dst[f"{conv}.bias"].copy_(bias)
            done.update({f"{conv}.weight", f"{conv}.bias"})
        for name, p in dst.items():
            if name not in done:
                p.copy_(src[name])


def _is_transposed(model, name: str) -> bool:
    from torch import nn

    mod = model.get_submodule(name)
    return isinstance(mod, (nn.ConvTranspose2d, nn.ConvTranspose3d))


def to_channels_last(model):
    """Store every 4D parameter channels-last and every 5D one channels_last_3d, in place.

    (``Module.to(memory_format=...)`` refuses a model that mixes 4D and 5D weights.)
    """
    import torch

    for p in model.parameters():
        fmt = {4: torch.channels_last, 5: torch.channels_last_3d}.get(p.dim())
        if fmt is not None:
            p.data = p.data.contiguous(memory_format=fmt)
    return model


def _cast_conv_weights(model, dtype) -> None:
    from torch import nn

    from .blocks import _Float32
    from .model import FLOAT32_IN_EVAL

    for name, mod in model.named_modules():
        if any(name == p or name.startswith(p + ".") for p in FLOAT32_IN_EVAL):
            continue
        if isinstance(mod, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d,
                            nn.Linear)) and not isinstance(mod, _Float32):
            for p in mod.parameters(recurse=False):
                p.data = p.data.to(dtype)


def prepare_for_inference(model, precision: str):
    """Fold BatchNorm, store weights channels-last and, for bf16, cast the convolution
    weights once (the ``Float32*`` layers keep theirs). In place; returns the model.

    ``precision`` is a resolved one ('fp32', 'bf16' or 'fp16'). The model then only runs in
    eval mode and, for bf16/fp16, under ``autocast(device, precision)``.
    """
    import torch

    if precision not in ("fp32", "bf16", "fp16"):
        raise ConfigError(f"prepare_for_inference precision {precision!r}: expected fp32, "
                          "bf16 or fp16 (resolve 'auto' first)")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    left = fold_batchnorm(model)
    if left:
        raise ValueError(f"{left} BatchNorm layers could not be folded")
    to_channels_last(model)
    if precision != "fp32":
        _cast_conv_weights(model, torch.bfloat16 if precision == "bf16" else torch.float16)
    setattr(model, PREPARED_ATTR, precision)
    return model


def compile_backbone(model) -> None:
    """Compile the prepared model's backbone with torch.compile (inductor, frozen weights).

    The trunk is most of the frame and has static shapes, so it compiles into a few fused
    kernels (convolutions with their activations, the squeeze-excite glue); the stages keep
    eager mode, as their candidate count changes with the temporal state. Compilation
    happens on the first frame (minutes on a small CPU; inductor caches it on disk for the
    next process) and once more for the first frame with shift caches. If it fails (no C
    compiler, an unsupported operation) the backbone runs eagerly from then on, with one
    warning: the answer does not depend on it.
    """
    import torch

    bb = model.backbone
    eager = bb.forward
    compiled = torch.compile(eager, dynamic=False, options={"freezing": True})
    current = {"fn": compiled}

    def forward(*args, **kwargs):
        fn = current["fn"]
        if fn is eager:
            return eager(*args, **kwargs)
        try:
            return fn(*args, **kwargs)
        except Exception as err:  # noqa: BLE001 - any compiler failure: fall back
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            log.warning("torch.compile of the backbone failed (%s); running it eagerly", first)
            current["fn"] = eager
            return eager(*args, **kwargs)

    bb.forward = forward
