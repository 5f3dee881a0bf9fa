"""torch → ONNX fp32: BatchNorm folded, dynamic batch, one file, and two graph forms.

Forms (the same function, different graphs; ``docs/export.md`` has the timings):

* ``"conv2d"`` — TacNet-II as written: 15×5 Conv2d over ``[L, T]``. Fastest in fp32.
* ``"taxel-major"`` — the same network in a ``[C, T, L]`` layout with the first
  convolution (one input channel, so a 75-deep im2col that int8 GEMM kernels use
  badly) rewritten as a Conv1d over time whose ``T`` input channels are the taxels
  and whose ``C·T`` outputs carry a banded weight. It does 3.2× the multiply-adds of
  that first layer but in a GEMM shape the int8 kernels run near peak; quantized,
  the whole network runs about twice as fast as the quantized ``conv2d`` form.

Both forms compute the same function up to float rounding; :func:`build_export_module`
checks that in torch before anything is exported.
"""

from __future__ import annotations

import copy
import io
import logging
import warnings
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from tactedge.errors import ConfigError
from tactedge.runtime.metadata import BATCH_DIM, INPUT_NAME, OUTPUT_NAMES

from .first_layer import Band, InputGrid

__all__ = ["FORMS", "MAX_BAND_BLOWUP", "OPSET", "Form", "SplitConv2d", "TaxelMajorTacNet",
           "auto_int8_form", "build_export_module", "is_tacnet", "fold_batchnorm", "split_input",
           "to_onnx_bytes"]

Form = Literal["conv2d", "taxel-major"]
FORMS: tuple[Form, ...] = ("conv2d", "taxel-major")
OPSET = 18
# The banded first layer does T / kx times the MACs of the 15×kx conv; measured worth it at
# 16 / 5 = 3.2 (int8 2× faster overall). Past this factor the zeros cost more than the shape gains.
MAX_BAND_BLOWUP = 4.0
# torch.export specializes a dimension seen as 1 to a constant; a batch of 2 keeps "N" symbolic.
_TRACE_BATCH = 2


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (eval mode) with every Conv2d→BatchNorm2d and Linear→BatchNorm1d
    pair folded into the conv / linear layer, the BatchNorm replaced by Identity.

    Folding here, not by the exporter, keeps the graph free of BatchNormalization
    whichever exporter runs, and lets quantization see one weight per layer.
    """
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        # ConvBlock-style modules: named parts conv + bn.
        conv, bn = getattr(module, "conv", None), getattr(module, "bn", None)
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            module.conv = fuse_conv_bn_eval(conv, bn)
            module.bn = nn.Identity()
        if isinstance(module, nn.Sequential):
            children = list(module.children())
            for i in range(len(children) - 1):
                a, b = children[i], children[i + 1]
                if isinstance(a, nn.Linear) and isinstance(b, nn.BatchNorm1d):
                    module[i] = fuse_linear_bn_eval(a, b)
                    module[i + 1] = nn.Identity()
                elif isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    module[i] = fuse_conv_bn_eval(a, b)
                    module[i + 1] = nn.Identity()
    left = [m for m in folded.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if left:
        raise ConfigError(f"cannot fold {len(left)} BatchNorm layer(s): unknown model layout")
    return folded


class TaxelMajorTacNet(nn.Module):
    """A BN-folded TacNet in ``[N, C, T, L]`` layout, first conv as a banded Conv1d.

    ``x: [N, 1, L, T]`` → ``(logits [N, K], embedding [N, C·T])``, the embedding in
    the original order (channel-major, then taxel): ``[N, C, T, 1]`` flattens
    exactly like the original ``[N, C, 1, T]``.
    """

    def __init__(self, folded: nn.Module, grid: InputGrid | None = None) -> None:
        super().__init__()
        net: Any = folded  # a TacNet: .cfg, .encoder.blocks[i].{conv, pool}, .head
        cfg = net.cfg
        blocks: list[Any] = list(net.encoder.blocks)
        self.taxels = t = int(cfg.taxels)
        self.length = int(cfg.length)
        first = blocks[0].conv
        if first.in_channels != 1:
            raise ConfigError("taxel-major form needs a single-channel first convolution")
        c1, kt, kx = first.out_channels, first.kernel_size[0], first.kernel_size[1]
        pt, px = first.padding[0], first.padding[1]
        w = first.weight.detach()  # [C, 1, kt, kx]
        banded = torch.zeros(c1, t, t, kt, dtype=w.dtype)  # [C, t_out, t_in, kt]
        for t_out in range(t):
            for j in range(kx):
                t_in = t_out + j - px
                if 0 <= t_in < t:  # zero padding over taxels = missing band entries
                    banded[:, t_out, t_in, :] = w[:, 0, :, j]
        weight = banded.reshape(c1 * t, t, kt)
        # The input split (export/first_layer.py): [xh, gain·r] meets [W, W/gain].
        self.grid = grid
        if grid is not None:
            weight = torch.cat([weight, weight / grid.gain], dim=1)
        self.band = Band(channels=c1, taxels=t, splits=1 if grid is None else 2, kt=kt,
                         kx=kx, px=px)
        self.conv1 = nn.Conv1d(weight.shape[1], c1 * t, kt, padding=pt)
        self.conv1.weight = nn.Parameter(weight.contiguous())
        bias = first.bias.detach() if first.bias is not None else torch.zeros(c1)
        self.conv1.bias = nn.Parameter(bias.repeat_interleave(t).contiguous())
        self.c1 = c1
        self.pool1 = int(blocks[0].pool.kernel_size[0])
        self.convs = nn.ModuleList()
        self.pools: list[int] = []
        for block in blocks[1:]:
            c = block.conv
            conv = nn.Conv2d(c.in_channels, c.out_channels, (c.kernel_size[1], c.kernel_size[0]),
                             padding=(c.padding[1], c.padding[0]))
            conv.weight = nn.Parameter(c.weight.detach().transpose(2, 3).contiguous())
            b = c.bias.detach() if c.bias is not None else torch.zeros(c.out_channels)
            conv.bias = nn.Parameter(b.clone())
            self.convs.append(conv)
            self.pools.append(int(block.pool.kernel_size[0]))
        self.head: nn.Module = net.head

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        n = x.shape[0]
        y = x.reshape(n, self.length, self.taxels).transpose(1, 2)  # [N, T, L]
        if self.grid is not None:
            y = split_input(y, self.grid)
        y = F.max_pool1d(F.relu(self.conv1(y)), self.pool1, self.pool1, ceil_mode=True)
        y = y.reshape(n, self.c1, self.taxels, -1)  # [N, C, T, L']
        for conv, p in zip(self.convs, self.pools, strict=True):
            y = F.max_pool2d(F.relu(conv(y)), (1, p), (1, p), ceil_mode=True)
        z = torch.flatten(y, 1)
        return self.head(z), z


def split_input(y: Tensor, grid: InputGrid) -> Tensor:
    """``[xh, gain·(y - xh)]`` on the channel axis (1); ``xh`` is ``y`` on the grid."""
    q = torch.clamp(torch.round(y / grid.scale) + grid.zero_point, 0.0, float(grid.qmax))
    xh = (q - grid.zero_point) * grid.scale
    return torch.cat([xh, (y - xh) * float(grid.gain)], dim=1)


class SplitConv2d(nn.Module):
    """A one-channel first Conv2d fed the input split of ``grid``: weights ``[W, W/gain]``
    over ``[xh, gain·r]``, the same function in float (``conv2d`` form's first layer)."""

    def __init__(self, conv: nn.Conv2d, grid: InputGrid) -> None:
        super().__init__()
        if conv.in_channels != 1 or conv.groups != 1:
            raise ConfigError("the input split needs a single-channel first convolution")
        self.grid = grid
        w = conv.weight.detach()
        c: Any = conv  # torch types the 2-d sizes as tuple[int, ...]
        self.conv = nn.Conv2d(2, c.out_channels, c.kernel_size, stride=c.stride,
                              padding=c.padding, dilation=c.dilation)
        self.conv.weight = nn.Parameter(torch.cat([w, w / grid.gain], dim=1).contiguous())
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(conv.out_channels)
        self.conv.bias = nn.Parameter(bias.clone())

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.conv(split_input(x, self.grid))
        return out


def is_tacnet(model: nn.Module) -> bool:
    enc = getattr(model, "encoder", None)
    return enc is not None and hasattr(enc, "blocks") and hasattr(model, "head")


def auto_int8_form(model: nn.Module) -> Form:
    """The int8 graph form for ``model``: ``taxel-major`` for TacNet on skins with few
    taxels (blow-up of the banded first layer ≤ :data:`MAX_BAND_BLOWUP`), else ``conv2d``."""
    if not is_tacnet(model):
        return "conv2d"
    cfg: Any = getattr(model, "cfg", None)
    taxels, kx = int(cfg.taxels), int(cfg.taxel_kernel)
    return "taxel-major" if taxels / kx <= MAX_BAND_BLOWUP else "conv2d"


def build_export_module(model: nn.Module, form: Form = "conv2d",
                        grid: InputGrid | None = None) -> nn.Module:
    """The eval-mode, BN-folded module that ``form`` exports, checked against ``model``.

    Models that are not TacNet (the linear baseline) have one form only; asking
    for ``taxel-major`` there gives the plain graph. ``grid``: split the first
    layer's input (TacNet only; see :mod:`.first_layer`).
    """
    if form not in FORMS:
        raise ConfigError(f"unknown graph form {form!r}; choose from {FORMS}")
    model = model.eval()
    folded = fold_batchnorm(model)
    out: nn.Module = folded
    if form == "taxel-major" and is_tacnet(folded):
        out = TaxelMajorTacNet(folded, grid).eval()
    elif grid is not None:
        if not is_tacnet(folded):
            raise ConfigError("the input split needs a TacNet")
        first: Any = folded.encoder.blocks[0]  # type: ignore[index, union-attr]
        first.conv = SplitConv2d(first.conv, grid)
    cfg = getattr(model, "cfg", None)
    if cfg is not None:
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(3, 1, int(cfg.length), int(cfg.taxels), generator=gen)
        with torch.no_grad():
            ref, got = model(x), out(x)
        for a, b, name in zip(ref, got, OUTPUT_NAMES, strict=True):
            err = float((a - b).abs().max())
            scale = max(1.0, float(a.abs().max()))
            if not err <= 1e-4 * scale:
                raise ConfigError(f"{form} form disagrees with the model on {name}: {err:.3g}")
    return out


def to_onnx_bytes(module: nn.Module, length: int, taxels: int, opset: int = OPSET) -> bytes:
    """Serialized ONNX of ``module`` with input ``window [N, 1, L, T]`` and outputs
    ``logits``, ``embedding``; weights inline (one file), batch dimension ``N`` dynamic.

    Uses the torch.export-based exporter (the default since torch 2.9): its graph
    optimizer leaves no Identity / Flatten leftovers and the batch dim is symbolic.
    """
    import onnx

    x = torch.zeros(_TRACE_BATCH, 1, length, taxels)
    batch = torch.export.Dim(BATCH_DIM, min=1)
    kwargs: dict[str, Any] = {
        "input_names": [INPUT_NAME],
        "output_names": list(OUTPUT_NAMES),
        "opset_version": opset,
        "dynamic_shapes": ({0: batch},),
        "dynamo": True,
        "external_data": False,
        "verbose": False,
    }
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo")]
    levels = [lg.level for lg in quiet]
    try:
        for lg in quiet:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(module, (x,), **kwargs)
    finally:
        for lg, lv in zip(quiet, levels, strict=True):
            lg.setLevel(lv)
    if program is None:  # pragma: no cover - the dynamo exporter always returns a program
        raise ConfigError("torch.onnx.export returned no program")
    proto = program.model_proto
    _name_batch_dim(proto)
    buf = io.BytesIO()
    buf.write(proto.SerializeToString())
    data = buf.getvalue()
    onnx.load_from_string(data)  # round-trip: the bytes are a whole model
    return data


def _name_batch_dim(proto: Any) -> None:
    """Give every graph input/output's first dimension the symbolic name ``N``."""
    for vi in list(proto.graph.input) + list(proto.graph.output):
        dims = vi.type.tensor_type.shape.dim
        if dims:
            dims[0].ClearField("dim_value")
            dims[0].dim_param = BATCH_DIM
