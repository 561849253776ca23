"""OpenAI's CLIP (ViT image tower, causal text transformer) in torch, written for mobigrasp, with
the parameter names of the released checkpoints (``visual.conv1``, ``visual.transformer.resblocks.N``,
``token_embedding``, ``text_projection``, ``logit_scale``...), so ``ViT-B-32.pt`` and its siblings
load by path.

The architecture is read off the state_dict's shapes, as OpenAI's own loader does: patch size and
width from ``visual.conv1``, the number of blocks from the ``resblocks`` indices, the input
resolution from the positional embedding, heads = width / 64. The ResNet image towers (RN50...)
are not supported: their checkpoints are refused with that reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from common.errors import ConfigError

MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)
HEAD_WIDTH = 64


class LayerNorm(nn.LayerNorm):
    """LayerNorm computed in float32 whatever the activations' dtype (fp16 on the GPU)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.float()).to(x.dtype)


class Attention(nn.Module):
    """Multi-head self-attention stored as torch's MultiheadAttention stores it (``in_proj_weight``,
    ``in_proj_bias``, ``out_proj``), run batch-first through scaled_dot_product_attention."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * width))
        self.out_proj = nn.Linear(width, width)
        nn.init.xavier_uniform_(self.in_proj_weight)

    def forward(self, x: torch.Tensor, causal: bool) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = F.linear(x, self.in_proj_weight, self.in_proj_bias).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, is_causal=causal)
        return self.out_proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.c_fc, self.c_proj = nn.Linear(width, 4 * width), nn.Linear(4 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.c_fc(x)
        return self.c_proj(h * torch.sigmoid(1.702 * h))  # CLIP's "QuickGELU"


class ResidualBlock(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.ln_1, self.attn, self.ln_2, self.mlp = LayerNorm(width), Attention(width, heads), LayerNorm(width), Mlp(width)

    def forward(self, x: torch.Tensor, causal: bool) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), causal)
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int, causal: bool) -> None:
        super().__init__()
        self.causal = causal
        self.resblocks = nn.ModuleList(ResidualBlock(width, heads) for _ in range(layers))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.resblocks:
            x = block(x, self.causal)
        return x


class VisionTransformer(nn.Module):
    def __init__(self, resolution: int, patch: int, width: int, layers: int, output_dim: int) -> None:
        super().__init__()
        self.resolution = resolution
        scale = width ** -0.5
        self.conv1 = nn.Conv2d(3, width, patch, patch, bias=False)
        self.class_embedding = nn.Parameter(scale * torch.randn(width))
        self.positional_embedding = nn.Parameter(scale * torch.randn((resolution // patch) ** 2 + 1, width))
        self.ln_pre = LayerNorm(width)
        self.transformer = Transformer(width, layers, width // HEAD_WIDTH, causal=False)
        self.ln_post = LayerNorm(width)
        self.proj = nn.Parameter(scale * torch.randn(width, output_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x).flatten(2).transpose(1, 2)
        cls = self.class_embedding.to(x.dtype).expand(x.shape[0], 1, -1)
        x = self.ln_pre(torch.cat([cls, x], dim=1) + self.positional_embedding.to(x.dtype))
        return self.ln_post(self.transformer(x)[:, 0]) @ self.proj


@dataclass(frozen=True)
class ClipConfig:
    embed_dim: int
    resolution: int
    vision_patch: int
    vision_width: int
    vision_layers: int
    context_length: int
    vocab_size: int
    text_width: int
    text_layers: int

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor]) -> ClipConfig:
        if "visual.proj" not in state:
            raise ConfigError("only CLIP's ViT image towers are supported (ViT-B/32, ViT-B/16, ViT-L/14...): this checkpoint has none")

        def blocks(prefix: str) -> int:
            return len({k[len(prefix):].split(".")[0] for k in state if k.startswith(prefix)})

        patch = state["visual.conv1.weight"].shape[-1]
        grid = round(math.sqrt(state["visual.positional_embedding"].shape[0] - 1))
        return cls(embed_dim=state["text_projection"].shape[1], resolution=patch * grid, vision_patch=patch,
                   vision_width=state["visual.conv1.weight"].shape[0], vision_layers=blocks("visual.transformer.resblocks."),
                   context_length=state["positional_embedding"].shape[0], vocab_size=state["token_embedding.weight"].shape[0],
                   text_width=state["ln_final.weight"].shape[0], text_layers=blocks("transformer.resblocks."))


class Clip(nn.Module):
    def __init__(self, cfg: ClipConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.visual = VisionTransformer(cfg.resolution, cfg.vision_patch, cfg.vision_width, cfg.vision_layers, cfg.embed_dim)
        self.token_embedding = nn.Embedding(cfg.vocab_size, cfg.text_width)
        self.positional_embedding = nn.Parameter(torch.randn(cfg.context_length, cfg.text_width) * 0.01)
        self.transformer = Transformer(cfg.text_width, cfg.text_layers, cfg.text_width // HEAD_WIDTH, causal=True)
        self.ln_final = LayerNorm(cfg.text_width)
        self.text_projection = nn.Parameter(torch.randn(cfg.text_width, cfg.embed_dim) * cfg.text_width ** -0.5)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, R, R) normalized with ``MEAN``/``STD`` -> (B, embed_dim), not normalized."""
        return self.visual(image.to(self.visual.conv1.weight.dtype))

    def encode_text(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, L) token ids, each row ``<sot> ... <eot> 0...`` -> (B, embed_dim), from the end token
        (the highest id in each row)."""
        dtype = self.visual.conv1.weight.dtype
        x = self.token_embedding(tokens).to(dtype) + self.positional_embedding[: tokens.shape[1]].to(dtype)
        x = self.ln_final(self.transformer(x))
        return x[torch.arange(x.shape[0]), tokens.argmax(dim=-1)] @ self.text_projection


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The weights of a CLIP checkpoint: OpenAI's TorchScript archives (``ViT-B-32.pt``) or a plain
    state_dict file (optionally under a ``state_dict`` key)."""
    if not Path(path).is_file():
        raise ConfigError(f"grounder_checkpoint: no such file {path}")
    try:
        state = torch.jit.load(str(path), map_location="cpu").state_dict()
    except (RuntimeError, ValueError):
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - pickle, zip and torch errors alike: not a usable file
            raise ConfigError(f"{path} is neither a TorchScript archive nor a torch state_dict: {exc}") from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ConfigError(f"{path} holds a {type(state).__name__}, not a state_dict")
    return {k: v for k, v in state.items() if k not in ("input_resolution", "context_length", "vocab_size")}


def load_clip(path: Path) -> Clip:
    state = read_state_dict(path)
    try:
        model = Clip(ClipConfig.from_state_dict(state))
        model.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
    except (KeyError, RuntimeError) as exc:
        raise ConfigError(f"{path} is not a CLIP ViT checkpoint: {exc}") from exc
    return model.eval()
