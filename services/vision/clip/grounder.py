"""The ``clip`` grounder: open-vocabulary text prompts ("the stapler", "a banana") over candidate
segments, with OpenAI's CLIP weights by path.

Each candidate is cut out of the frame: a square around its mask with a margin, the pixels off
the mask dimmed towards grey so that CLIP looks at the object and not at its neighbours. The crop
is resized to the model's input (bicubic) and normalized with CLIP's statistics. The text's
noun phrase (the prompt less its ordering words and fillers) goes through the prompt template.
Candidates are scored by the softmax, over candidates, of CLIP's scaled cosine similarity; those
scoring at least ``keep_ratio`` times the best are the matches. Ordering words ("the biggest", "on the left", "the
nearest") then sort the matches as the ``words`` grounder does; otherwise the most similar comes
first. A prompt with no noun phrase ("the nearest one") leaves every candidate in.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from common.errors import ConfigError
from services.vision.clip.model import MEAN, STD, load_clip
from services.vision.clip.tokenizer import Tokenizer
from services.vision.grounding import ORDERING, Region, order, words_of
from services.vision.segmentation import SegmentationError

MERGES_FILE = "bpe_simple_vocab_16e6.txt.gz"
FILLERS = {"the", "a", "an", "one", "ones", "object", "objects", "thing", "item", "on", "in", "at", "of", "to", "side",
           "most", "please", "pick", "grab", "take", "get", "up", "me", "that", "this", "is"}


class ClipGrounder:
    name = "clip"

    def __init__(self, checkpoint: Path | None = None, vocab: Path | None = None, device: str = "auto",
                 template: str = "a photo of {}.", keep_ratio: float = 0.5, margin: float = 0.15) -> None:
        if checkpoint is None:
            raise ConfigError("the clip grounder needs grounder_checkpoint: the path of a CLIP ViT checkpoint (ViT-B-32.pt...)")
        if "{}" not in template:
            raise ConfigError(f"grounder template {template!r} has no {{}} for the phrase")
        self.device = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device))
        self.dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        self.model = load_clip(Path(checkpoint)).to(self.device, self.dtype)
        self.tokenizer = Tokenizer(Path(vocab) if vocab is not None else Path(checkpoint).parent / MERGES_FILE)
        self.template, self.keep_ratio, self.margin = template, keep_ratio, margin
        self._mean = torch.tensor(MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(STD, device=self.device).view(1, 3, 1, 1)

    def crop(self, rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The model's input for one candidate: (R, R, 3) uint8."""
        h, w = mask.shape
        ys, xs = np.nonzero(mask)
        cx, cy = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
        side = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1) * (1 + 2 * self.margin)
        x0, y0 = int(max(0, cx - side / 2)), int(max(0, cy - side / 2))
        x1, y1 = int(min(w, cx + side / 2)), int(min(h, cy + side / 2))
        patch = rgb[y0:y1, x0:x1].astype(np.float32)
        grey = np.array(MEAN, np.float32) * 255
        off = ~mask[y0:y1, x0:x1]
        patch[off] = 0.25 * patch[off] + 0.75 * grey
        size = self.model.cfg.resolution
        return cv2.resize(patch, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)

    @torch.inference_mode()
    def similarities(self, phrase: str, rgb: np.ndarray, masks: list[np.ndarray]) -> np.ndarray:
        """CLIP's softmax over the candidates for ``phrase`` (sums to 1)."""
        crops = np.stack([self.crop(rgb, m) for m in masks])
        x = torch.as_tensor(crops, device=self.device).permute(0, 3, 1, 2).float() / 255.0
        x = ((x - self._mean) / self._std).to(self.dtype)
        image = self.model.encode_image(x).float()
        tokens = self.tokenizer([self.template.format(phrase)], self.model.cfg.context_length).to(self.device)
        text = self.model.encode_text(tokens).float()
        image = image / image.norm(dim=-1, keepdim=True)
        text = text / text.norm(dim=-1, keepdim=True)
        logits = self.model.logit_scale.float().exp() * (image @ text.T)[:, 0]
        return logits.softmax(0).cpu().numpy()

    def ground(self, text: str, regions: list[Region], rgb: np.ndarray) -> list[int]:
        if not regions:
            raise SegmentationError("no candidate objects to ground the text on")
        words = words_of(text)
        phrase = " ".join(w for w in words if w not in ORDERING and w not in FILLERS)
        keep = list(range(len(regions)))
        if phrase:
            p = self.similarities(phrase, rgb, [r.mask for r in regions])
            keep = sorted((i for i in keep if p[i] >= self.keep_ratio * p.max()), key=lambda i: -p[i])
        ordered = order(set(words), regions, keep)
        return ordered if ordered is not None else keep
