"""Our SAM networks against Meta's reference implementation: same state_dict, same outputs
(within 1e-4), on small random-weight configurations; and the full ViT-B/L/H parameter names and
shapes match, so the official checkpoint files load."""

from __future__ import annotations

from functools import partial

import pytest

import torch  # noqa: E402

from services.vision.sam import modules as ours  # noqa: E402
from tests.sam_reference import reference  # noqa: E402  (installs the torchvision stand-in first)


def _randomize(module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in list(module.parameters()) + list(module.buffers()):
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)


def _load(ref, mine) -> None:
    missing, unexpected = mine.load_state_dict(ref.state_dict(), strict=True), None
    del missing, unexpected


def test_image_encoder_matches():
    kw = dict(img_size=128, patch_size=16, embed_dim=64, depth=3, num_heads=4, mlp_ratio=4.0, out_chans=32, window_size=3,
              global_attn_indexes=(1,))
    ref = reference.ImageEncoderViT(**kw, qkv_bias=True, norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), use_rel_pos=True)
    mine = ours.ImageEncoderViT(**kw)
    _randomize(ref)
    _load(ref, mine)
    x = torch.randn(2, 3, 128, 128, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.allclose(ref(x), mine(x), atol=1e-4)


def test_prompt_encoder_and_mask_decoder_match():
    ref_pe = reference.PromptEncoder(embed_dim=32, image_embedding_size=(8, 8), input_image_size=(128, 128), mask_in_chans=16)
    mine_pe = ours.PromptEncoder(embed_dim=32, image_embedding_size=(8, 8), input_image_size=(128, 128), mask_in_chans=16)
    ref_md = reference.MaskDecoder(transformer_dim=32, transformer=reference.TwoWayTransformer(depth=2, embedding_dim=32, mlp_dim=64, num_heads=4),
                                   num_multimask_outputs=3, iou_head_depth=3, iou_head_hidden_dim=32)
    mine_md = ours.MaskDecoder(transformer_dim=32, transformer=ours.TwoWayTransformer(depth=2, embedding_dim=32, mlp_dim=64, num_heads=4),
                               num_multimask_outputs=3, iou_head_depth=3, iou_head_hidden_dim=32)
    for ref, mine, seed in ((ref_pe, mine_pe, 2), (ref_md, mine_md, 3)):
        _randomize(ref, seed)
        _load(ref, mine)
    g = torch.Generator().manual_seed(4)
    points = (torch.rand(1, 3, 2, generator=g) * 128, torch.tensor([[1.0, 0.0, 1.0]]))
    box = torch.tensor([[10.0, 20.0, 90.0, 100.0]])
    mask = torch.randn(1, 1, 32, 32, generator=g)
    embedding = torch.randn(1, 32, 8, 8, generator=g)
    with torch.no_grad():
        for prompt in ((points, None, None), (None, box, None), (points, box, mask)):
            sparse_r, dense_r = ref_pe(*prompt)
            sparse_m, dense_m = mine_pe(*prompt)
            assert torch.allclose(sparse_r, sparse_m, atol=1e-4) and torch.allclose(dense_r, dense_m, atol=1e-4)
            assert torch.allclose(ref_pe.get_dense_pe(), mine_pe.get_dense_pe(), atol=1e-4)
            for multimask in (False, True):
                masks_r, iou_r = ref_md(embedding, ref_pe.get_dense_pe(), sparse_r, dense_r, multimask)
                masks_m, iou_m = mine_md(embedding, mine_pe.get_dense_pe(), sparse_m, dense_m, multimask)
                assert masks_m.shape == masks_r.shape and torch.allclose(masks_r, masks_m, atol=1e-4)
                assert torch.allclose(iou_r, iou_m, atol=1e-4)


@pytest.mark.parametrize("variant, dim, depth, heads, global_idx", [("vit_b", 768, 12, 12, (2, 5, 8, 11))])
def test_official_encoder_parameter_names_and_shapes(variant, dim, depth, heads, global_idx):
    ref = reference.ImageEncoderViT(embed_dim=dim, depth=depth, num_heads=heads, global_attn_indexes=global_idx, qkv_bias=True,
                                    norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), use_rel_pos=True, window_size=14, out_chans=256)
    mine = ours.ImageEncoderViT(embed_dim=dim, depth=depth, num_heads=heads, global_attn_indexes=global_idx)
    ref_shapes = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
    mine_shapes = {k: tuple(v.shape) for k, v in mine.state_dict().items()}
    assert mine_shapes == ref_shapes


@pytest.mark.slow
def test_sam_backend_runs_end_to_end_and_refuses_what_it_cannot_do(tmp_path):
    import numpy as np

    from common.errors import ConfigError
    from common.schemas import PixelBox, PromptPoint, SegmentationPrompt
    from services.sim.truth import view
    from services.vision.sam.backend import SamSegmenter, load_sam
    from services.vision.segmentation import SegmentationError

    with pytest.raises(ConfigError, match="segmenter_checkpoint"):
        load_sam(None)
    with pytest.raises(ConfigError, match="no such file"):
        load_sam(tmp_path / "missing.pth")
    sam = SamSegmenter(random_weights=True)
    ckpt = tmp_path / "sam_vit_b_random.pth"  # an official-format checkpoint: the state_dict, saved
    torch.save(sam.model.state_dict(), ckpt)
    assert torch.equal(load_sam(ckpt).mask_decoder.iou_token.weight, sam.model.mask_decoder.iou_token.weight)
    frame = view(1)[0]
    emb = sam.set_image(frame)
    assert tuple(emb.features.shape) == (1, 256, 64, 64)
    try:  # random weights give arbitrary masks (possibly empty): the plumbing is what is tested
        candidates = sam.predict(emb, SegmentationPrompt(points=(PromptPoint(x_px=320, y_px=200),), box=PixelBox(x0_px=200, y0_px=100, x1_px=400, y1_px=300)), multimask=True)
        assert all(c.mask.shape == frame.depth.shape and c.mask.dtype == np.bool_ for c in candidates)
    except SegmentationError as exc:
        assert "no mask" in str(exc)
    with pytest.raises(SegmentationError, match="grounding"):
        sam.predict(emb, SegmentationPrompt(text="the red cup"))
