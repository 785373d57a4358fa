"""Counting what TemporalStereo computes: MACs per part, and the machine's matmul ceiling.

MACs come from forward hooks on Conv2d/Conv3d/ConvTranspose2d/3d/Linear plus a
TorchFunctionMode for matmul/mm/bmm/einsum, attributed to backbone / coarse / fine / precise
by the module that runs them. ``tsmap bench`` and bench/network.py both report them.
"""

from __future__ import annotations

import time

import torch
from torch import nn
from torch.overrides import TorchFunctionMode

PARTS = (("aggregation.coarse", "coarse"), ("aggregation.fine", "fine"),
         ("aggregation.precise", "precise"), ("backbone", "backbone"))


def _part(name: str) -> str:
    for prefix, part in PARTS:
        if name.startswith(prefix):
            return part
    return "other"


def _conv_macs(m: nn.Module, inp: torch.Tensor, out: torch.Tensor) -> int:
    k = 1
    for s in m.kernel_size:
        k *= s
    if isinstance(m, (nn.ConvTranspose2d, nn.ConvTranspose3d)):
        # Every input element is multiplied into k * out_channels / groups outputs.
        return inp.numel() * k * m.out_channels // m.groups
    return out.numel() * k * m.in_channels // m.groups


class MacCounter(TorchFunctionMode):
    """Counts multiply-accumulates of convolutions, linear layers and matmuls per part."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.macs: dict[str, int] = {}
        self._stack: list[str] = []
        self._handles = []

    def _add(self, n: int) -> None:
        part = _part(self._stack[-1]) if self._stack else "other"
        self.macs[part] = self.macs.get(part, 0) + int(n)

    def __enter__(self):
        for name, m in self.model.named_modules():
            self._handles.append(m.register_forward_pre_hook(
                lambda mod, args, name=name: self._stack.append(name)))
            leaf = isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d,
                                  nn.Linear))

            def post(mod, args, out, leaf=leaf):
                if leaf:
                    if isinstance(mod, nn.Linear):
                        self._add(out.numel() * mod.in_features)
                    else:
                        self._add(_conv_macs(mod, args[0], out))
                self._stack.pop()

            self._handles.append(m.register_forward_hook(post))
        return super().__enter__()

    def __exit__(self, *exc):
        for h in self._handles:
            h.remove()
        return super().__exit__(*exc)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if func in (torch.matmul, torch.Tensor.matmul, torch.Tensor.__matmul__, torch.mm,
                    torch.bmm, torch.Tensor.mm, torch.Tensor.bmm):
            a = args[0]
            self._add(out.numel() * a.shape[-1])
        elif func is torch.einsum:
            # Not used by the model; counted as the product of all distinct index sizes.
            eq, ops = args[0], args[1:]
            sizes = {}
            for term, t in zip(eq.split("->")[0].split(","), ops, strict=False):
                for ch, s in zip(term.strip(), t.shape, strict=False):
                    sizes[ch] = s
            n = 1
            for s in sizes.values():
                n *= s
            self._add(n)
        return out


def count_macs(model: nn.Module, *inputs, **kw) -> dict[str, int]:
    """MACs of one forward call per part (backbone, coarse, fine, precise, other) and total."""
    counter = MacCounter(model)
    with torch.no_grad(), counter:
        model(*inputs, **kw)
    macs = dict(counter.macs)
    macs["total"] = sum(macs.values())
    return macs


def matmul_gflops(device: torch.device | None = None, runs: int = 5, n: int = 2048,
                  dtype: torch.dtype = torch.float32) -> float:
    """Best matmul throughput of ``runs`` (GFLOP/s, 2 n^3 flops per n x n product) in
    ``dtype``: the machine's ceiling for that dtype (the best run is the least disturbed)."""
    device = torch.device(device or "cpu")
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    torch.matmul(a, b)
    times = []
    for _ in range(runs):
        synchronize(device)
        t = time.perf_counter()
        torch.matmul(a, b)
        synchronize(device)
        times.append(time.perf_counter() - t)
    return 2 * n ** 3 / min(times) / 1e9


def synchronize(device: torch.device) -> None:
    """Wait for queued GPU work so wall-clock timings measure it (no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize()


def calibrate_batchnorm(model: nn.Module, left: torch.Tensor, right: torch.Tensor) -> None:
    """Set every BatchNorm's statistics from two forwards of the benchmark pair (train mode,
    cumulative averages), then back to eval mode.

    At their initial statistics (mean 0, variance 1) the BatchNorms of a random network pass
    its activations on unnormalised: in the full config they grow by orders of magnitude, and
    SiLU's exponential takes a slow path on such values. Trained weights keep activations near
    unit scale, as calibrated ones do, and time alike (docs/experiments/network-speed.md).
    """
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None
    model.train()
    with torch.no_grad():
        for _ in range(2):
            model(left, right)
    model.eval()
