"""MobileSAM's image encoder: a TinyViT distilled from SAM's ViT-H (Zhang et al. 2023, "Faster
Segment Anything"), written for mobigrasp (no timm, no torchvision).

Parameter names are those of the official ``mobile_sam.pt`` (``image_encoder.patch_embed.seq.0.c``,
``image_encoder.layers.N.blocks.M.attn.qkv``, ``image_encoder.neck.*``...), so the checkpoint loads
with ``load_state_dict``. Shape of the network at 1024x1024: a two-conv stem to 1/4 resolution; a
stage of inverted-residual convolutions (MBConv); three stages of windowed attention with learned
per-offset biases, each block followed by a depth-wise "local" convolution and an MLP; patch
merging between stages halves the resolution except into the last stage (MobileSAM keeps 64x64
there so the embedding has SAM's shape); a conv neck to 256 channels. The output is SAM's
256x64x64 embedding, so SAM's prompt encoder and mask decoder follow unchanged.

The ImageNet classifier head that the checkpoint also carries (``norm_head``, ``head``) is not
part of the segmenter; the loader drops it.
"""

from __future__ import annotations

import itertools
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from services.vision.sam.modules import LayerNorm2d

MOBILE_SAM = dict(embed_dims=(64, 128, 160, 320), depths=(2, 2, 6, 2), num_heads=(2, 4, 5, 10), window_sizes=(7, 7, 14, 7))
"""``vit_t``: the configuration of the released MobileSAM checkpoint (TinyViT-5M at 1024 px)."""
CLASSIFIER_KEYS = ("norm_head.", "head.")


class Conv2dBN(nn.Sequential):
    """A bias-free convolution and a batch norm, under the names ``c`` and ``bn``."""

    def __init__(self, cin: int, cout: int, kernel: int = 1, stride: int = 1, pad: int = 0, groups: int = 1) -> None:
        super().__init__()
        self.c = nn.Conv2d(cin, cout, kernel, stride, pad, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    @torch.no_grad()
    def folded(self) -> nn.Conv2d:
        """One convolution equal to this pair in eval mode (the batch norm folded into it)."""
        c, bn = self.c, self.bn
        if bn.running_mean is None or bn.running_var is None:
            raise RuntimeError("Conv2dBN.folded: the batch norm keeps no running statistics")
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        # nn.Conv2d holds kernel_size, stride and a padding given as a number (as in __init__) as pairs
        kernel, stride, pad = cast(tuple[int, int], c.kernel_size), cast(tuple[int, int], c.stride), cast(tuple[int, int], c.padding)
        conv = nn.Conv2d(c.in_channels, c.out_channels, kernel, stride, pad, groups=c.groups, bias=True)
        if conv.bias is None:
            raise RuntimeError("Conv2dBN.folded: nn.Conv2d(bias=True) made no bias")
        conv.weight.copy_(c.weight * scale[:, None, None, None])
        conv.bias.copy_(bn.bias - bn.running_mean * scale)
        return conv.to(c.weight.device, c.weight.dtype)


def fold_batch_norms_(module: nn.Module) -> int:
    """Replace every ``Conv2dBN`` under ``module`` by its folded convolution; returns how many."""
    count = 0
    for name, child in module.named_children():
        if isinstance(child, Conv2dBN):
            setattr(module, name, child.folded())
            count += 1
        else:
            count += fold_batch_norms_(child)
    return count


class PatchEmbed(nn.Module):
    """Two stride-2 3x3 convolutions: the image at 1/4 resolution, ``dim`` channels."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.seq = nn.Sequential(Conv2dBN(3, dim // 2, 3, 2, 1), nn.GELU(), Conv2dBN(dim // 2, dim, 3, 2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.seq(x)


class MBConv(nn.Module):
    """Inverted residual: expand x4 (1x1), depth-wise 3x3, project (1x1), add, GELU."""

    def __init__(self, dim: int, expand: float = 4.0) -> None:
        super().__init__()
        hidden = int(dim * expand)
        self.conv1 = Conv2dBN(dim, hidden)
        self.conv2 = Conv2dBN(hidden, hidden, 3, 1, 1, groups=hidden)
        self.conv3 = Conv2dBN(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.gelu(self.conv2(F.gelu(self.conv1(x))))
        return F.gelu(self.conv3(y) + x)


class PatchMerging(nn.Module):
    """1x1 to the next width, a depth-wise 3x3 with ``stride``, 1x1; tokens out (B, H*W, C)."""

    def __init__(self, hw: tuple[int, int], dim: int, out_dim: int, stride: int) -> None:
        super().__init__()
        self.hw = hw
        self.conv1 = Conv2dBN(dim, out_dim)
        self.conv2 = Conv2dBN(out_dim, out_dim, 3, stride, 1, groups=out_dim)
        self.conv3 = Conv2dBN(out_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim == 3:  # tokens from an attention stage
            x = x.view(x.shape[0], *self.hw, -1).permute(0, 3, 1, 2)
        x = self.conv3(F.gelu(self.conv2(F.gelu(self.conv1(x)))))
        return x.flatten(2).transpose(1, 2)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.norm, self.fc1, self.fc2 = nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(self.norm(x))))


class WindowAttention(nn.Module):
    """Multi-head attention inside one ``window`` x ``window`` window, with a learned bias per head
    and per (|dy|, |dx|) offset between the two tokens (LeViT's attention bias)."""

    attention_bias_idxs: torch.Tensor  # a buffer, registered in __init__

    def __init__(self, dim: int, heads: int, window: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        cells = list(itertools.product(range(window), range(window)))
        offsets: dict[tuple[int, int], int] = {}
        index = [offsets.setdefault((abs(a[0] - b[0]), abs(a[1] - b[1])), len(offsets)) for a in cells for b in cells]
        self.attention_biases = nn.Parameter(torch.zeros(heads, len(offsets)))
        self.register_buffer("attention_bias_idxs", torch.tensor(index).view(len(cells), len(cells)), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        qkv = self.qkv(self.norm(x)).view(b, n, self.heads, 3 * self.head_dim).permute(0, 2, 1, 3)
        q, k, v = qkv.split(self.head_dim, dim=-1)
        bias = self.attention_biases[:, self.attention_bias_idxs].to(q.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # scale 1/sqrt(head_dim), as TinyViT
        return self.proj(out.transpose(1, 2).reshape(b, n, -1))


class TinyViTBlock(nn.Module):
    """Windowed attention (zero-padded to whole windows), a depth-wise 3x3 over the token grid, an
    MLP; residual around the attention and the MLP."""

    def __init__(self, dim: int, hw: tuple[int, int], heads: int, window: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.hw, self.window = hw, window
        self.attn = WindowAttention(dim, heads, window)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.local_conv = Conv2dBN(dim, dim, 3, 1, 1, groups=dim)

    def _windowed(self, x: torch.Tensor) -> torch.Tensor:
        (h, w), ws = self.hw, self.window
        b, n, c = x.shape
        if h == ws and w == ws:
            return self.attn(x)
        grid = F.pad(x.view(b, h, w, c), (0, 0, 0, -w % ws, 0, -h % ws))
        ph, pw = grid.shape[1], grid.shape[2]
        win = grid.view(b, ph // ws, ws, pw // ws, ws, c).transpose(2, 3).reshape(-1, ws * ws, c)
        out = self.attn(win).view(b, ph // ws, pw // ws, ws, ws, c).transpose(2, 3).reshape(b, ph, pw, c)
        return out[:, :h, :w].reshape(b, n, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        (h, w) = self.hw
        b, n, c = x.shape
        x = x + self._windowed(x)
        x = self.local_conv(x.transpose(1, 2).reshape(b, c, h, w)).view(b, c, n).transpose(1, 2)
        return x + self.mlp(x)


class Stage(nn.Module):
    """``blocks`` then an optional ``downsample`` (the checkpoint's ConvLayer / BasicLayer)."""

    def __init__(self, blocks: list[nn.Module], downsample: nn.Module | None) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(blocks)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x)
        return x if self.downsample is None else self.downsample(x)


class TinyViT(nn.Module):
    """The MobileSAM image encoder; ``forward`` maps (B, 3, S, S) to (B, 256, S/16, S/16)."""

    def __init__(self, img_size: int = 1024, embed_dims=MOBILE_SAM["embed_dims"], depths=MOBILE_SAM["depths"],
                 num_heads=MOBILE_SAM["num_heads"], window_sizes=MOBILE_SAM["window_sizes"], mlp_ratio: float = 4.0,
                 out_chans: int = 256) -> None:
        super().__init__()
        if img_size % 16:
            raise ValueError(f"TinyViT img_size {img_size} is not a multiple of 16")
        self.patch_embed = PatchEmbed(embed_dims[0])
        res = img_size // 4
        stages: list[nn.Module] = []
        last = len(depths) - 1
        for i, (dim, depth) in enumerate(zip(embed_dims, depths)):
            stride = 1 if i + 1 == last else 2  # MobileSAM: no downsampling into the last stage
            hw = (res, res)
            down = PatchMerging(hw, dim, embed_dims[i + 1], stride) if i < last else None
            if i == 0:
                blocks: list[nn.Module] = [MBConv(dim) for _ in range(depth)]
            else:
                blocks = [TinyViTBlock(dim, hw, num_heads[i], window_sizes[i], mlp_ratio) for _ in range(depth)]
            stages.append(Stage(blocks, down))
            if i < last:
                res = (res + stride - 1) // stride
        self.layers = nn.ModuleList(stages)
        self.out_hw = (res, res)
        self.neck = nn.Sequential(nn.Conv2d(embed_dims[-1], out_chans, 1, bias=False), LayerNorm2d(out_chans),
                                  nn.Conv2d(out_chans, out_chans, 3, padding=1, bias=False), LayerNorm2d(out_chans))
        self.channels_last = False

    def prepare_for_inference_(self) -> TinyViT:
        """Fold the batch norms into the convolutions and keep activations channels-last: the same
        function (within float rounding) at about 1.5x the speed on CPU. Changes the state_dict's
        layout, so do it after loading a checkpoint, on a model that will not be trained or saved."""
        self.eval()
        fold_batch_norms_(self)
        self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it
        self.channels_last = True
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.patch_embed(x)
        for stage in self.layers:
            x = stage(x)
        b, _, c = x.shape
        return self.neck(x.view(b, *self.out_hw, c).permute(0, 3, 1, 2))
