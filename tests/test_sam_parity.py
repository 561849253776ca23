"""Our SAM networks against the reference implementations: same state_dict, same outputs (within
1e-4). SAM (Meta's ``segment_anything``) on small random-weight configurations, with the full
ViT-B parameter names and shapes; MobileSAM (its TinyViT file, as packaged in
``segment_anything_hq``) at its released configuration and 1024 px, through a checkpoint file in
the official layout, so the official checkpoint files load and behave."""

from __future__ import annotations

from functools import partial

import pytest
import torch  # noqa: E402

from services.vision.sam import modules as ours  # noqa: E402
from tests.support.sam_reference import ReferenceTinyViT, reference  # noqa: E402  (installs the stand-ins first)


def _randomize(module, seed: int = 0) -> None:
    """Random parameters and buffers; batch-norm variances positive, as trained ones are."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in list(module.named_parameters()) + list(module.named_buffers()):
            if name.endswith("running_var"):
                p.copy_(torch.rand(p.shape, generator=g) + 0.5)
            elif p.dtype.is_floating_point:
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


def _reference_mobile_sam():
    """MobileSAM as its authors build it (``build_sam_vit_t``): TinyViT-5M with its ImageNet head,
    SAM's prompt encoder and mask decoder."""
    encoder = ReferenceTinyViT(img_size=1024, in_chans=3, num_classes=1000, embed_dims=[64, 128, 160, 320], depths=[2, 2, 6, 2],
                               num_heads=[2, 4, 5, 10], window_sizes=[7, 7, 14, 7], mlp_ratio=4.0, drop_rate=0.0, drop_path_rate=0.0,
                               use_checkpoint=False, mbconv_expand_ratio=4.0, local_conv_size=3, layer_lr_decay=0.8)
    return reference.Sam(image_encoder=encoder,
                         prompt_encoder=reference.PromptEncoder(embed_dim=256, image_embedding_size=(64, 64), input_image_size=(1024, 1024), mask_in_chans=16),
                         mask_decoder=reference.MaskDecoder(num_multimask_outputs=3, transformer=reference.TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8),
                                                            transformer_dim=256, iou_head_depth=3, iou_head_hidden_dim=256),
                         pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375])


def test_mobile_sam_checkpoint_loads_and_matches_the_reference(tmp_path):
    from services.vision.sam.backend import load_sam

    ref = _reference_mobile_sam()
    _randomize(ref, 5)
    ref.eval()
    ckpt = tmp_path / "mobile_sam_random.pt"  # the official layout: the full state_dict, head included
    torch.save(ref.state_dict(), ckpt)
    mine = load_sam(ckpt, "vit_t")
    assert any(k.startswith("image_encoder.head.") for k in ref.state_dict())  # the file does carry the classifier
    x = torch.randn(1, 3, 1024, 1024, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        want = ref.image_encoder(x)[0]  # this packaging also returns intermediate embeddings
        got = mine.image_encoder(x)
        assert got.shape == (1, 256, 64, 64) and torch.allclose(want, got, atol=1e-4)
        mine.image_encoder.prepare_for_inference_()  # folded batch norms, channels-last: same function
        assert torch.allclose(want, mine.image_encoder(x), atol=1e-4)
        points = (torch.tensor([[[300.0, 400.0], [700.0, 500.0]]]), torch.tensor([[1.0, 0.0]]))
        sparse_r, dense_r = ref.prompt_encoder(points, None, None)
        sparse_m, dense_m = mine.prompt_encoder(points, None, None)
        masks_r, iou_r = ref.mask_decoder(want, ref.prompt_encoder.get_dense_pe(), sparse_r, dense_r, True)
        masks_m, iou_m = mine.mask_decoder(got, mine.prompt_encoder.get_dense_pe(), sparse_m, dense_m, True)
    assert torch.allclose(masks_r, masks_m, atol=1e-4) and torch.allclose(iou_r, iou_m, atol=1e-4)


def test_checkpoint_files_that_are_not_the_variant_are_refused(tmp_path):
    from common.errors import ConfigError
    from services.vision.sam.backend import load_sam

    tiny = load_sam(None, "vit_t", random_weights=True)
    wrong = tmp_path / "mobile_sam.pt"
    torch.save(tiny.state_dict(), wrong)
    with pytest.raises(ConfigError, match="not a SAM vit_b checkpoint"):
        load_sam(wrong, "vit_b")
    partial_state = {k: v for k, v in tiny.state_dict().items() if not k.startswith("mask_decoder.")}
    torch.save(partial_state, tmp_path / "partial.pt")
    with pytest.raises(ConfigError, match="lacks"):
        load_sam(tmp_path / "partial.pt", "vit_t")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a torch state_dict"):
        load_sam(tmp_path / "garbage.pt", "vit_t")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(ConfigError, match="not a state_dict"):
        load_sam(tmp_path / "list.pt", "vit_t")
    with pytest.raises(ConfigError, match="unknown SAM variant"):
        load_sam(None, "vit_x", random_weights=True)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sam", "mobilesam"])
def test_sam_backend_runs_end_to_end_and_refuses_what_it_cannot_do(tmp_path, backend):
    import numpy as np

    from common.errors import ConfigError
    from common.runtime.driver import load_driver
    from common.schemas import PixelBox, PromptPoint, SegmentationPrompt
    from services.sim.truth import view
    from services.vision.sam.backend import load_sam
    from services.vision.segmentation import BACKENDS, SegmentationError

    variant = "vit_t" if backend == "mobilesam" else "vit_b"
    with pytest.raises(ConfigError, match="segmenter_checkpoint"):
        load_sam(None, variant)
    with pytest.raises(ConfigError, match="no such file"):
        load_sam(tmp_path / "missing.pth", variant)
    ckpt = tmp_path / f"{variant}_random.pth"  # an official-format checkpoint: the state_dict, saved
    torch.save(load_sam(None, variant, random_weights=True).state_dict(), ckpt)
    sam = load_driver(BACKENDS, backend, checkpoint=ckpt, device="cpu")
    assert sam.name == backend and sam.variant == variant
    assert torch.equal(load_sam(ckpt, variant).mask_decoder.iou_token.weight, sam.model.mask_decoder.iou_token.weight)
    frame = view(1)[0]
    emb = sam.set_image(frame)
    assert tuple(emb.features.shape) == (1, 256, 64, 64)
    try:  # random weights give arbitrary masks (possibly empty): the plumbing is what is tested
        candidates = sam.predict(emb, SegmentationPrompt(points=(PromptPoint(x_px=320, y_px=200),), box=PixelBox(x0_px=200, y0_px=100, x1_px=400, y1_px=300)), multimask=True)
        assert all(c.mask.shape == frame.depth.shape and c.mask.dtype == np.bool_ for c in candidates)
    except SegmentationError as exc:
        assert "no mask" in str(exc)
    # text: the RGB-D proposals and the grounder pick, SAM refines from the pick's box (with random
    # weights the refinement is arbitrary; the pick is checked through the box it was given)
    picks = sam.proposals.predict(sam.proposals.set_image(frame), SegmentationPrompt(text="the biggest object"), multimask=True)
    grounded = sam.predict(emb, SegmentationPrompt(text="the biggest object"), multimask=True)
    assert len(grounded) == len(picks) >= 1
    assert all(g.mask.shape == frame.depth.shape and 0 <= g.score <= p.score for g, p in zip(grounded, picks))
    with pytest.raises(SegmentationError, match="nothing purple"):  # scene 1: orange, yellow and black objects
        sam.predict(emb, SegmentationPrompt(text="the purple ball"))
