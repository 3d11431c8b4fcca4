"""Spatial-transformer crop / place and the glimpse proposal (paper Algorithm 1 step 4, appendix)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from torchrl_swb.nn.glimpse import GlimpseEncoder, GlimpseProposal, crop, pixel_box, place


def _blocks(B, K, N, H, W, h, w, gen):
    """Random integer-aligned pixel blocks: tops/lefts [B, K, N] and their boxes [B, K, N, 4]."""
    rows = torch.randint(0, H - h + 1, (B, K, N), generator=gen)
    cols = torch.randint(0, W - w + 1, (B, K, N), generator=gen)
    boxes = torch.stack(
        [torch.stack([pixel_box(r, c, h, w, (H, W)) for r, c in zip(rr.flatten().tolist(), cc.flatten().tolist())])
         for rr, cc in zip(rows, cols)]
    ).view(B, K, N, 4)
    return rows, cols, boxes


def test_crop_of_pixel_block_equals_slicing():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 64, 48, generator=gen)
    rows, cols, boxes = _blocks(2, 3, 4, 64, 48, 16, 16, gen)
    g = crop(x, boxes, 16)  # [B, K, N, 3, 16, 16]
    assert g.shape == (2, 3, 4, 3, 16, 16)
    for b in range(2):
        for k in range(3):
            for n in range(4):
                r, c = rows[b, k, n].item(), cols[b, k, n].item()
                torch.testing.assert_close(g[b, k, n], x[b, :, r:r + 16, c:c + 16], atol=1e-5, rtol=0)


def test_crop_non_square_and_downsampling():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(1, 3, 64, 64, generator=gen)
    # 16 rows x 8 columns block to a (16, 8) glimpse: exact
    box = pixel_box(5, 9, 16, 8, (64, 64))
    torch.testing.assert_close(crop(x, box[None], (16, 8))[0], x[0, :, 5:21, 9:17], atol=1e-5, rtol=0)
    # a 32 x 32 block to 16 x 16 samples between pixel pairs: the 2 x 2 average
    box = pixel_box(10, 20, 32, 32, (64, 64))
    expected = F.avg_pool2d(x[:, :, 10:42, 20:52], 2)[0]
    torch.testing.assert_close(crop(x, box[None], 16)[0], expected, atol=1e-5, rtol=0)


def test_crop_outside_image_is_zero():
    x = torch.ones(1, 3, 32, 32)
    box = torch.tensor([[3.0, 3.0, 0.2, 0.2]])  # centred far right-below the image
    assert crop(x, box, 8).abs().max() == 0


def test_place_of_crop_reproduces_block():
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(2, 3, 64, 64, generator=gen)
    rows, cols, boxes = _blocks(2, 2, 3, 64, 64, 16, 16, gen)
    canvas = place(crop(x, boxes, 16), boxes, 64)  # [B, K, N, 3, 64, 64]
    for b in range(2):
        for k in range(2):
            for n in range(3):
                r, c = rows[b, k, n].item(), cols[b, k, n].item()
                mask = torch.zeros(64, 64, dtype=torch.bool)
                mask[r:r + 16, c:c + 16] = True
                torch.testing.assert_close(canvas[b, k, n][:, mask], x[b][:, mask], atol=1e-5, rtol=0)
                assert canvas[b, k, n][:, ~mask].abs().max() < 1e-6


def test_place_upsamples_into_a_larger_box():
    # a constant 4 x 4 glimpse in an 8 x 8 box: the constant inside, a bilinear fade of at most
    # half a glimpse pixel (one canvas pixel) past the box edge, zero beyond
    canvas = place(torch.full((1, 1, 4, 4), 0.7), pixel_box(4, 4, 8, 8, (16, 16))[None], 16)[0, 0]
    torch.testing.assert_close(canvas[5:11, 5:11], torch.full((6, 6), 0.7))
    outside = torch.ones(16, 16, dtype=torch.bool)
    outside[3:13, 3:13] = False
    assert canvas[outside].abs().max() == 0


def test_crop_is_differentiable_in_image_and_box():
    x = torch.rand(1, 3, 32, 32, requires_grad=True)
    box = torch.tensor([[[0.1, -0.2, 0.3, 0.4]]], requires_grad=True)
    crop(x, box, 8).sum().backward()
    assert x.grad.abs().sum() > 0 and box.grad.abs().sum() > 0


def test_proposal_untrained_is_slot_box_and_null_falls_back():
    torch.manual_seed(0)
    prop = GlimpseProposal(file_dim=5)
    files = torch.randn(2, 3, 4, 5)
    slot_box = torch.cat([torch.zeros(2, 1, 4), torch.rand(2, 6, 4) * 0.5 + 0.1], dim=1)  # [B, M+1, 4]
    match = torch.randint(0, 7, (2, 3, 4))
    match[0, 0, 0] = 0
    file_box = torch.rand(2, 3, 4, 4) * 0.5 + 0.1
    box = prop(files, slot_box, match, file_box)
    for b in range(2):
        for k in range(3):
            for n in range(4):
                m = match[b, k, n].item()
                want = file_box[b, k, n] if m == 0 else slot_box[b, m]
                torch.testing.assert_close(box[b, k, n], want)
    whole = prop(files, slot_box, match)[0, 0, 0]
    torch.testing.assert_close(whole, torch.tensor([0.0, 0.0, 1.0, 1.0]))


def test_proposal_refinement_is_trainable_and_depends_on_the_file():
    torch.manual_seed(0)
    prop = GlimpseProposal(file_dim=5)
    files = torch.randn(1, 2, 3, 5)
    slot_box = torch.rand(1, 4, 4) * 0.5 + 0.1
    slot_box.requires_grad_(True)
    match = torch.randint(1, 4, (1, 2, 3))
    prop(files, slot_box, match).sum().backward()
    assert prop.mlp[-1].weight.grad.abs().sum() > 0 and slot_box.grad.abs().sum() > 0
    with torch.no_grad():
        prop.mlp[-1].weight.normal_()
    a = prop(files, slot_box, match)
    b = prop(files + 1.0, slot_box, match)
    assert (a - b).abs().max() > 1e-3
    plain = GlimpseProposal(file_dim=5, refine=False)
    torch.testing.assert_close(plain(files + 1.0, slot_box, match), plain(files, slot_box, match))


def test_glimpse_encoder_gradients_reach_image_box_and_parameters():
    torch.manual_seed(0)
    enc = GlimpseEncoder(out_dim=16, channels=(8, 8))
    x = torch.rand(2, 3, 64, 64, requires_grad=True)
    box = (torch.tensor([0.0, 0.0, 0.25, 0.25]) + 0.1 * torch.randn(2, 3, 4, 4)).requires_grad_(True)
    e = enc.crop_and_encode(x, box)
    assert e.shape == (2, 3, 4, 16)
    e.square().sum().backward()
    assert x.grad.abs().sum() > 0 and box.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())
    # batched encoding equals encoding each glimpse alone
    g = crop(x.detach(), box.detach(), 16)
    torch.testing.assert_close(enc(g)[1, 2, 3], enc(g[1, 2, 3][None])[0], atol=1e-5, rtol=1e-5)


def test_crop_and_encode_rows_encodes_only_the_chosen_glimpses():
    torch.manual_seed(0)
    enc = GlimpseEncoder(out_dim=16, channels=(8, 8))
    x = torch.rand(2, 3, 32, 32)
    box = torch.tensor([0.0, 0.0, 0.25, 0.25]) + 0.1 * torch.randn(2, 3, 4, 4)
    rows = torch.rand(2, 3, 4) < 0.5
    seen = []
    enc.net.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].shape[0]))
    full = enc.crop_and_encode(x, box)
    part = enc.crop_and_encode(x, box, rows)
    assert seen == [24, int(rows.sum())]  # the skipped glimpses never reach the network
    torch.testing.assert_close(part[rows], full[rows], atol=1e-5, rtol=1e-5)
    assert (part[~rows] == 0).all()
    with pytest.raises(ValueError, match=r"rows must be a bool tensor of shape \[\*B, \*S\] = \(2, 3, 4\)"):
        enc.crop_and_encode(x, box, rows.float())


def test_bad_shapes_are_refused_with_names():
    x = torch.rand(2, 3, 32, 32)
    with pytest.raises(ValueError, match=r"where .*\(3, 4, 4\)"):
        crop(x, torch.rand(3, 4, 4), 8)
    with pytest.raises(TypeError, match="x must be a floating-point"):
        crop(x.to(torch.uint8), torch.rand(2, 4, 4), 8)
    with pytest.raises(ValueError, match=r"glimpse .*\(2, 3, 8\)"):
        GlimpseEncoder()(torch.rand(2, 3, 8))
    with pytest.raises(ValueError, match="files"):
        GlimpseProposal(file_dim=5)(torch.rand(2, 3, 4, 6), torch.rand(2, 5, 4), torch.zeros(2, 3, 4, dtype=torch.long))
