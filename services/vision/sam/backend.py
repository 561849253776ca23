"""SAM and MobileSAM as a mobigrasp segmentation backend: the official ``sam_vit_{b,l,h}.pth`` and
``mobile_sam.pt`` (variant ``vit_t``: a TinyViT image encoder, SAM's prompt encoder and mask
decoder) loaded by path, on the GPU in fp16 when there is one, on the CPU otherwise.

``set_image`` resizes the longest side to 1024 px (OpenCV, not torchvision), normalizes with
SAM's pixel statistics, pads to 1024x1024 and runs the image encoder once; ``predict`` encodes the
prompt (clicks, box) in the resized frame, runs the mask decoder, and upsamples the low-resolution
masks back to the frame's size. Free-hand strokes become clicks along the stroke. A text prompt
takes the embedded RGB-D object proposals, lets the grounder (``words`` or ``clip``) pick among
them, and refines each pick with SAM from its box.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from common.errors import ConfigError
from common.schemas import RGBDFrame, SegmentationPrompt
from services.vision.grounding import Grounder
from services.vision.rgbd_segmenter import RGBDSegmenter
from services.vision.sam.modules import ImageEncoderViT, MaskDecoder, PromptEncoder, TwoWayTransformer
from services.vision.sam.tiny_vit import CLASSIFIER_KEYS, TinyViT
from services.vision.segmentation import Candidate, SegmentationError, check_prompt

VARIANTS: dict[str, tuple[int, int, int, tuple[int, ...]] | None] = {  # embed_dim, depth, heads, global attention blocks: as Meta's build_sam
    "vit_b": (768, 12, 12, (2, 5, 8, 11)),
    "vit_l": (1024, 24, 16, (5, 11, 17, 23)),
    "vit_h": (1280, 32, 16, (7, 15, 23, 31)),
    "vit_t": None,  # MobileSAM: TinyViT-5M (services/vision/sam/tiny_vit.py)
}
IMAGE_SIZE = 1024
PIXEL_MEAN = (123.675, 116.28, 103.53)
PIXEL_STD = (58.395, 57.12, 57.375)


class SamModel(torch.nn.Module):
    """The three networks under the checkpoint's names (``image_encoder.*``, ``prompt_encoder.*``,
    ``mask_decoder.*``, plus ``pixel_mean``/``pixel_std``)."""

    pixel_mean: torch.Tensor  # buffers, registered in __init__
    pixel_std: torch.Tensor

    def __init__(self, variant: str = "vit_b") -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ConfigError(f"unknown SAM variant {variant!r}; one of {', '.join(VARIANTS)}")
        spec = VARIANTS[variant]
        if spec is None:  # vit_t
            self.image_encoder: torch.nn.Module = TinyViT()
        else:
            dim, depth, heads, global_idx = spec
            self.image_encoder = ImageEncoderViT(embed_dim=dim, depth=depth, num_heads=heads, global_attn_indexes=global_idx)
        self.prompt_encoder = PromptEncoder()
        self.mask_decoder = MaskDecoder(transformer=TwoWayTransformer())
        self.register_buffer("pixel_mean", torch.tensor(PIXEL_MEAN).view(-1, 1, 1), False)
        self.register_buffer("pixel_std", torch.tensor(PIXEL_STD).view(-1, 1, 1), False)


def load_sam(checkpoint: Path | None, variant: str = "vit_b", *, random_weights: bool = False) -> SamModel:
    """A SAM model with the weights of ``checkpoint`` (an official ``.pth``/``.pt``). ``random_weights``
    is for tests and benchmarks only; a deployment without a checkpoint is a configuration error."""
    model = SamModel(variant)
    if checkpoint is None:
        if not random_weights:
            raise ConfigError("the sam backend needs segmenter_checkpoint: the path of sam_vit_b/l/h .pth or mobile_sam.pt")
        return model.eval()
    if not Path(checkpoint).is_file():
        raise ConfigError(f"segmenter_checkpoint: no such file {checkpoint}")
    try:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - pickle, zip and torch errors alike: not a usable file
        raise ConfigError(f"{checkpoint} is not a torch state_dict file: {exc}") from exc
    if not isinstance(state, dict):
        raise ConfigError(f"{checkpoint} holds a {type(state).__name__}, not a state_dict")
    # what the official files carry besides the segmenter: MobileSAM's ImageNet head, index buffers
    ignored = tuple(f"image_encoder.{k}" for k in CLASSIFIER_KEYS)
    state = {k: v for k, v in state.items() if not k.startswith(ignored) and not k.endswith("attention_bias_idxs")}
    unexpected = [k for k in state if k not in model.state_dict()]
    if unexpected:
        raise ConfigError(f"{checkpoint} is not a SAM {variant} checkpoint: {len(unexpected)} unexpected parameters (first: {unexpected[0]})")
    try:
        model.load_state_dict(state, strict=False)
    except RuntimeError as exc:
        raise ConfigError(f"{checkpoint} is not a SAM {variant} checkpoint: {exc}") from exc
    missing = [k for k in model.state_dict() if k not in state and not k.startswith("pixel_")]
    if missing:
        raise ConfigError(f"{checkpoint} lacks {len(missing)} {variant} parameters (first: {missing[0]})")
    return model.eval()


@dataclass
class SamEmbedding:
    features: torch.Tensor
    original_hw: tuple[int, int]
    resized_hw: tuple[int, int]
    frame: RGBDFrame  # for text prompts: the RGB-D proposals are computed from it when asked


class SamSegmenter:
    """The ``sam`` backend."""

    name = "sam"

    def __init__(self, checkpoint: Path | None = None, variant: str = "vit_b", device: str = "auto", random_weights: bool = False,
                 grounder: Grounder | None = None) -> None:
        self.proposals = RGBDSegmenter(grounder=grounder)
        self.device = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device))
        self.dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        model = load_sam(checkpoint, variant, random_weights=random_weights)
        if isinstance(model.image_encoder, TinyViT):  # fold its batch norms (in fp32), channels-last
            model.image_encoder.prepare_for_inference_()
        self.variant = variant
        self.model = model.to(self.device, self.dtype)

    @torch.inference_mode()
    def set_image(self, frame: RGBDFrame) -> SamEmbedding:
        h, w = frame.color.shape[:2]
        scale = IMAGE_SIZE / max(h, w)
        nh, nw = int(h * scale + 0.5), int(w * scale + 0.5)
        resized = cv2.resize(frame.color, (nw, nh), interpolation=cv2.INTER_LINEAR)
        x = torch.as_tensor(resized, device=self.device).permute(2, 0, 1).to(self.dtype)
        x = (x - self.model.pixel_mean.to(self.dtype)) / self.model.pixel_std.to(self.dtype)
        x = F.pad(x, (0, IMAGE_SIZE - nw, 0, IMAGE_SIZE - nh)).unsqueeze(0)
        return SamEmbedding(self.model.image_encoder(x), (h, w), (nh, nw), frame)

    @torch.inference_mode()
    def predict(self, emb: SamEmbedding, prompt: SegmentationPrompt, multimask: bool = False) -> list[Candidate]:
        h, w = emb.original_hw
        check_prompt(prompt, w, h)
        if prompt.text and not (prompt.points or prompt.box or prompt.strokes):
            return self._ground(emb, prompt, multimask)
        sx, sy = emb.resized_hw[1] / w, emb.resized_hw[0] / h
        points = [(p.x_px, p.y_px, 1.0 if p.positive else 0.0) for p in prompt.points]
        for stroke in prompt.strokes:  # a stroke: a few clicks along it
            for x, y in stroke.points_px[:: max(1, len(stroke.points_px) // 5)]:
                points.append((x, y, 1.0 if stroke.positive else 0.0))
        coords = labels = None
        if points:
            arr = torch.tensor([[(x * sx, y * sy) for x, y, _ in points]], device=self.device, dtype=self.dtype)
            coords, labels = arr, torch.tensor([[lab for *_, lab in points]], device=self.device)
        box = None
        if prompt.box is not None:
            b = prompt.box
            box = torch.tensor([[b.x0_px * sx, b.y0_px * sy, b.x1_px * sx, b.y1_px * sy]], device=self.device, dtype=self.dtype)
        pe = self.model.prompt_encoder
        sparse, dense = pe((coords, labels) if coords is not None else None, box, None)
        low, iou = self.model.mask_decoder(emb.features, pe.get_dense_pe().to(self.dtype), sparse.to(self.dtype), dense.to(self.dtype),
                                           multimask or len(points) + (box is not None) == 1)
        masks = F.interpolate(low.float(), (IMAGE_SIZE, IMAGE_SIZE), mode="bilinear", align_corners=False)
        masks = masks[..., : emb.resized_hw[0], : emb.resized_hw[1]]
        masks = F.interpolate(masks, (h, w), mode="bilinear", align_corners=False)[0] > 0.0
        scores = iou[0].float().cpu().numpy()
        order = np.argsort(-scores)
        out = [Candidate(masks[i].cpu().numpy(), float(np.clip(scores[i], 0, 1))) for i in order if masks[i].any()]
        if not out:
            raise SegmentationError("SAM found no mask for this prompt")
        return out if multimask else out[:1]


    def _ground(self, emb: SamEmbedding, prompt: SegmentationPrompt, multimask: bool) -> list[Candidate]:
        picks = self.proposals.predict(self.proposals.set_image(emb.frame), prompt, multimask)
        out = []
        for pick in picks:
            try:
                refined = self.predict(emb, SegmentationPrompt(box=pick.box))[0]
                out.append(Candidate(refined.mask, min(pick.score, refined.score)))
            except SegmentationError:  # SAM found nothing in the box: the proposal stands
                out.append(pick)
        return out


class MobileSamSegmenter(SamSegmenter):
    """The ``mobilesam`` backend: ``sam`` with the ``vit_t`` variant (``mobile_sam.pt``)."""

    name = "mobilesam"

    def __init__(self, checkpoint: Path | None = None, device: str = "auto", random_weights: bool = False,
                 grounder: Grounder | None = None) -> None:
        super().__init__(checkpoint, "vit_t", device, random_weights, grounder)
