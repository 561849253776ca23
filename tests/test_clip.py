"""The ``clip`` grounder: our CLIP against OpenAI's modeling and tokenizer code (same weights, same
outputs within 1e-4; same token ids with the released merges file), checkpoints in both official
forms (a TorchScript archive and a state_dict), typed refusals, and the grounding rules."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from common.errors import ConfigError
from services.vision.clip.grounder import MERGES_FILE, ClipGrounder
from services.vision.clip.model import load_clip
from services.vision.clip.tokenizer import Tokenizer
from services.vision.grounding import Region
from tests.support.clip_reference import MERGES_FILE as REFERENCE_MERGES
from tests.support.clip_reference import simple_tokenizer, tiny_reference

PHRASES = ["the red cup", "A photo of the BIGGEST box on the left!", "the robot's gripper, 3 cm wide", "café crème &amp; naïve ‘quotes’",
           "x_y__z 12345 ...", "tabs\tand\n\nnew   lines", "日本語のカップ", "an apple 🍎", "it's, we're, they'll, I'd, you've, I'm",
           "<|startoftext|> literal specials <|endoftext|>", ""]


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    """A checkpoint directory as deployed: a random-weight CLIP and the merges file beside it."""
    d = tmp_path_factory.mktemp("clip")
    torch.save(tiny_reference().state_dict(), d / "clip_tiny.pt")
    shutil.copy(REFERENCE_MERGES, d / MERGES_FILE)
    return d


def test_tokenizer_gives_openais_ids():
    ours, ref = Tokenizer(REFERENCE_MERGES), simple_tokenizer.SimpleTokenizer(str(REFERENCE_MERGES))
    for text in PHRASES:
        assert ours.encode(text) == ref.encode(text), text
    rows = ours(["the red cup", "word " * 100], context_length=16)
    sot, eot = ref.encoder["<|startoftext|>"], ref.encoder["<|endoftext|>"]
    assert rows[0, :5].tolist() == [sot, *ref.encode("the red cup"), eot] and rows[0, 5:].eq(0).all()
    assert rows[1, 0] == sot and rows[1, -1] == eot and rows.shape == (2, 16)  # cut, still ending in <eot>


@pytest.mark.parametrize("form", ["state_dict", "torchscript"])
def test_model_matches_openais_from_either_checkpoint_form(tmp_path, form):
    ref = tiny_reference(1)
    g = torch.Generator().manual_seed(2)
    image = torch.randn(3, 3, 32, 32, generator=g)
    tokens = torch.zeros(2, 16, dtype=torch.long)
    tokens[0, :4] = torch.tensor([49406, 320, 1125, 49407])
    tokens[1, :6] = torch.tensor([49406, 518, 736, 1937, 269, 49407])
    path = tmp_path / "clip.pt"
    if form == "state_dict":
        torch.save(ref.state_dict(), path)
    else:  # OpenAI's released files are TorchScript archives
        torch.jit.trace(ref, (image, tokens)).save(str(path))
    ours = load_clip(path)
    assert ours.cfg.resolution == 32 and ours.cfg.vision_layers == 2 and ours.cfg.text_layers == 2 and ours.cfg.context_length == 16
    with torch.no_grad():
        assert torch.allclose(ref.encode_image(image), ours.encode_image(image), atol=1e-4)
        assert torch.allclose(ref.encode_text(tokens), ours.encode_text(tokens), atol=1e-4)


def test_bad_checkpoints_and_settings_are_refused(tmp_path, clip_dir):
    with pytest.raises(ConfigError, match="grounder_checkpoint"):
        ClipGrounder(None)
    with pytest.raises(ConfigError, match="no such file"):
        load_clip(tmp_path / "missing.pt")
    (tmp_path / "garbage.pt").write_bytes(b"\x00not a checkpoint")
    with pytest.raises(ConfigError, match="neither a TorchScript archive nor a torch state_dict"):
        load_clip(tmp_path / "garbage.pt")
    resnet = {k: v for k, v in tiny_reference().state_dict().items() if not k.startswith("visual.")}
    resnet["visual.layer1.0.conv1.weight"] = torch.zeros(8, 8, 1, 1)
    torch.save(resnet, tmp_path / "rn50.pt")
    with pytest.raises(ConfigError, match="only CLIP's ViT image towers"):
        load_clip(tmp_path / "rn50.pt")
    state = tiny_reference().state_dict()
    del state["ln_final.bias"]
    torch.save(state, tmp_path / "partial.pt")
    with pytest.raises(ConfigError, match="not a CLIP ViT checkpoint"):
        load_clip(tmp_path / "partial.pt")
    shutil.copy(clip_dir / "clip_tiny.pt", tmp_path / "alone.pt")
    with pytest.raises(ConfigError, match="grounder_vocab: no such file"):
        ClipGrounder(tmp_path / "alone.pt")
    (tmp_path / "bad_vocab.txt.gz").write_bytes(b"plain text")
    with pytest.raises(ConfigError, match="gzipped merges"):
        ClipGrounder(tmp_path / "alone.pt", vocab=tmp_path / "bad_vocab.txt.gz")
    with pytest.raises(ConfigError, match="template"):
        ClipGrounder(clip_dir / "clip_tiny.pt", template="a photo")


def _regions() -> tuple[np.ndarray, list[Region]]:
    rgb = np.full((120, 160, 3), 90, np.uint8)
    masks = []
    for x0, size, colour in ((10, 30, (200, 30, 30)), (70, 20, (30, 200, 30)), (110, 40, (30, 30, 200))):
        m = np.zeros((120, 160), bool)
        m[40:40 + size, x0:x0 + size] = True
        rgb[m] = colour
        masks.append(m)
    regions = [Region(m, "x", int(m.sum()), float(np.nonzero(m)[1].mean()), depth, 1.0) for m, depth in zip(masks, (0.6, 0.4, 0.8))]
    return rgb, regions


def test_grounding_rules_over_clip_scores(clip_dir, monkeypatch):
    grounder = ClipGrounder(clip_dir / "clip_tiny.pt", device="cpu")
    rgb, regions = _regions()
    p = grounder.similarities("stapler", rgb, [r.mask for r in regions])  # the real model, random weights
    assert p.shape == (3,) and abs(p.sum() - 1) < 1e-5
    crop = grounder.crop(rgb, regions[0].mask)
    assert crop.shape == (32, 32, 3) and crop.dtype == np.uint8
    assert tuple(crop[16, 16]) == (200, 30, 30)  # the object, centred and untouched; around it, dimmed
    assert np.abs(crop[1, 1].astype(int) - np.array([0.25 * 90 + 0.75 * 255 * m for m in (0.48145466, 0.4578275, 0.40821073)])).max() <= 2

    phrases = []

    def fake(phrase, rgb, masks):
        phrases.append(phrase)
        return np.array([0.45, 0.15, 0.40])

    monkeypatch.setattr(grounder, "similarities", fake)
    assert grounder.ground("the red stapler", regions, rgb) == [0, 2]  # the matches (>= half the best), most similar first
    assert grounder.ground("the biggest stapler", regions, rgb) == [2, 0]  # ordering words sort the matches
    assert grounder.ground("the stapler on the left", regions, rgb) == [0, 2]
    assert grounder.ground("the farthest stapler", regions, rgb) == [2, 0]
    assert phrases == ["red stapler", "stapler", "stapler", "stapler"]  # ordering words and fillers never reach CLIP
    assert grounder.ground("the nearest one", regions, rgb) == [1, 0, 2]  # no noun phrase: every candidate, ordered
    assert len(phrases) == 4
    with pytest.raises(Exception, match="no candidate"):
        grounder.ground("the cup", [], rgb)
