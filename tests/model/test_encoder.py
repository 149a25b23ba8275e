"""V-JEPA 2 encoder: token positions, 3D RoPE, masking, weight loading, EMA teacher."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from dawn_data.errors import DawnDataError
from dawn_model.ema import ema_update, make_teacher, momentum_schedule
from dawn_model.modules.encoder import EncoderConfig, VJEPA2Encoder, sincos_3d
from dawn_model.modules.rope import apply_rope, full_grid_positions, grid_positions, rope_1d
from dawn_model.weights import load_hf_encoder, load_official_encoder, load_pretrained_encoder

TINY = dict(img_height=64, img_width=128, frames=4, dim=64, depth=2, heads=4)


def tiny_encoder(seed: int = 0, **overrides) -> VJEPA2Encoder:
    torch.manual_seed(seed)
    model = VJEPA2Encoder(EncoderConfig(**{**TINY, **overrides})).eval()
    # random non-trivial norms and biases so that a wrong mapping of any tensor changes the output, and
    # large q / k weights so that attention (hence RoPE) shapes the output instead of averaging it away
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias") or "norm" in name:
                p.add_(0.1 * torch.randn_like(p))
            if name.endswith("attn.qkv.weight"):
                p.mul_(10.0)
    return model


def video(b: int = 2, t: int = 4, h: int = 64, w: int = 128, seed: int = 1) -> torch.Tensor:
    return torch.randn(b, 3, t, h, w, generator=torch.Generator().manual_seed(seed))


# ----------------------------------------------------------------------------- positions


def test_token_positions_paper_grid_is_2x16x32_row_major():
    cfg = EncoderConfig()
    assert cfg.grid == (2, 16, 32) and cfg.num_tokens == 1024
    positions = full_grid_positions(cfg.grid)
    expected = torch.tensor(list(itertools.product(range(2), range(16), range(32))))
    assert positions.shape == (1024, 3) and positions.dtype == torch.long
    assert torch.equal(positions, expected)
    # token 16 is column 16 of row 0; a decoder that assumes a 16 x 16 grid would put it at row 1, column 0
    assert positions[16].tolist() == [0, 0, 16]
    assert positions[512].tolist() == [1, 0, 0]
    assert positions[1023].tolist() == [1, 15, 31]


def test_token_positions_match_patch_embedding_order():
    model = tiny_encoder()
    t, h, w = model.cfg.grid  # (2, 4, 8)
    # a clip whose every tubelet is constant with value encoding its (t, h, w)
    clip = torch.zeros(1, 3, 4, 64, 128)
    for ti, hi, wi in itertools.product(range(t), range(h), range(w)):
        clip[:, :, 2 * ti : 2 * ti + 2, 16 * hi : 16 * hi + 16, 16 * wi : 16 * wi + 16] = (
            100 * ti + 10 * hi + wi
        )
    conv = model.patch_embed.proj
    with torch.no_grad():
        conv.weight.zero_()
        conv.bias.zero_()
        conv.weight[0, 0] = 1.0 / conv.weight[0, 0].numel()  # channel 0 = mean of the tubelet's red channel
        tokens = model.patch_embed(clip)[0, :, 0]  # (N,)
    pos = model.token_positions()
    assert pos.shape == (t * h * w, 3)
    assert torch.allclose(tokens, (100 * pos[:, 0] + 10 * pos[:, 1] + pos[:, 2]).float(), atol=1e-4)


def test_grid_positions_decodes_arbitrary_ids_on_non_square_grid():
    ids = torch.tensor([[0, 7, 8, 31, 32, 63]])
    assert grid_positions(ids, (2, 4, 8)).tolist() == [
        [[0, 0, 0], [0, 0, 7], [0, 1, 0], [0, 3, 7], [1, 0, 0], [1, 3, 7]]
    ]


# ----------------------------------------------------------------------------- forward and RoPE


def test_output_shape_non_square_and_final_norm():
    model = tiny_encoder()
    out = model(video())
    assert out.shape == (2, 2 * 4 * 8, 64)
    # the last op is the final LayerNorm: undo its affine part and every token has zero mean
    normed = (out - model.norm.bias) / model.norm.weight
    assert torch.allclose(normed.mean(-1), torch.zeros(2, 64), atol=1e-4)
    # other clip lengths and sizes work with the same weights
    assert model(video(b=1, t=2, h=32, w=48)).shape == (1, 1 * 2 * 3, 64)
    with pytest.raises(ValueError, match="multiple"):
        model(video(b=1, t=3))


def _explicit_vjepa_rotation(x: torch.Tensor, pos: tuple[int, int, int]) -> torch.Tensor:
    """Channel-by-channel V-JEPA 2 RoPE of one head vector x (head_dim,), written out with loops."""
    head_dim = x.shape[0]
    d = 2 * ((head_dim // 3) // 2)
    out = x.clone()
    for axis in range(3):
        for j in range(0, d, 2):
            a, b = axis * d + j, axis * d + j + 1
            # tiled tables: channel c of the block uses frequency index c mod d/2
            theta_a = pos[axis] * 10000 ** (-(j % (d // 2)) / (d / 2))
            theta_b = pos[axis] * 10000 ** (-((j + 1) % (d // 2)) / (d / 2))
            out[a] = x[a] * math.cos(theta_a) - x[b] * math.sin(theta_a)
            out[b] = x[b] * math.cos(theta_b) + x[a] * math.sin(theta_b)
    return out


def test_attention_uses_true_3d_positions_against_explicit_rotation():
    model = tiny_encoder(depth=1)
    clip = video(b=1)
    with torch.no_grad():
        out = model(clip)
        block = model.blocks[0]
        x = model.patch_embed(clip)[0]  # (N, dim)
        qkv = block.attn.qkv(block.norm1(x)).view(x.shape[0], 3, 4, 16)  # (N, qkv, heads, head_dim)
        q, k, v = qkv.unbind(1)
        t, h, w = model.cfg.grid
        positions = list(itertools.product(range(t), range(h), range(w)))
        q = torch.stack([torch.stack([_explicit_vjepa_rotation(q[i, hd], p) for hd in range(4)])
                         for i, p in enumerate(positions)])  # fmt: skip
        k = torch.stack([torch.stack([_explicit_vjepa_rotation(k[i, hd], p) for hd in range(4)])
                         for i, p in enumerate(positions)])  # fmt: skip
        attn = torch.softmax(torch.einsum("ihd,jhd->hij", q, k) / 4.0, dim=-1)  # (heads, N, N)
        y = torch.einsum("hij,jhd->ihd", attn, v).reshape(x.shape[0], 64)
        x = x + block.attn.proj(y)
        x = x + block.mlp(block.norm2(x))
        expected = model.norm(x)
    assert torch.allclose(out[0], expected, atol=1e-5)


def test_masked_forward_uses_true_positions():
    model = tiny_encoder()
    clip = video()
    with torch.no_grad():
        full = model(clip)  # (2, 64, 64)
        # a permutation of all tokens: full attention is equivariant once every token keeps its position
        perm = torch.stack([torch.randperm(64, generator=torch.Generator().manual_seed(s)) for s in (3, 4)])
        permuted = model(clip, masks=perm)
        assert torch.allclose(
            permuted, torch.gather(full, 1, perm.unsqueeze(-1).expand(-1, -1, 64)), atol=1e-5
        )
        # keep the top-left 2 x 4 patches of both time steps: the same as encoding the cropped clip alone,
        # which only holds if kept tokens are placed at their (t, h, w) on the 4 x 8 grid
        keep = torch.tensor([t * 32 + h * 8 + w for t in range(2) for h in range(2) for w in range(4)])
        masked = model(clip, masks=keep.expand(2, -1))
        cropped = model(clip[..., :32, :64])
        assert masked.shape == (2, 16, 64)
        assert torch.allclose(masked, cropped, atol=1e-5)
        # the top-right block holds other positions, so it is not the same as encoding that crop alone
        keep_right = keep + 4
        shifted = model(clip, masks=keep_right.expand(2, -1))
        assert (shifted - model(clip[..., :32, 64:])).abs().max() > 0.05


def test_masks_per_sample_and_list_of_masks():
    model = tiny_encoder()
    clip = video()
    gen = torch.Generator().manual_seed(5)
    m1 = torch.stack([torch.randperm(64, generator=gen)[:20] for _ in range(2)])
    m2 = torch.stack([torch.randperm(64, generator=gen)[:20] for _ in range(2)])
    with torch.no_grad():
        both = model(clip, masks=[m1, m2])
        assert both.shape == (4, 20, 64)
        for i, (mask, b) in enumerate([(m1, 0), (m1, 1), (m2, 0), (m2, 1)]):
            single = model(clip[b : b + 1], masks=mask[b : b + 1])
            assert torch.allclose(both[i], single[0], atol=1e-5)
    with pytest.raises(ValueError, match="indices"):
        model(clip, masks=torch.full((2, 3), 64))


def test_rope_1d_is_a_rotation_with_relative_scores():
    cos, sin = rope_1d(torch.arange(12), 16)
    assert cos.shape == sin.shape == (12, 16)
    q, k = torch.randn(16), torch.randn(16)
    qr = apply_rope(q.expand(12, 16), cos, sin)
    kr = apply_rope(k.expand(12, 16), cos, sin)
    assert torch.allclose(qr.norm(dim=-1), q.norm().expand(12), atol=1e-5)
    scores = qr @ kr.T  # depends on i - j only
    assert torch.allclose(scores[3, 1], scores[10, 8], atol=1e-5)
    assert torch.allclose(scores[0, 5], scores[6, 11], atol=1e-5)
    # channel i pairs with channel i + dim/2 (rotate-half), angle pos * base^(-2i/dim)
    x = torch.zeros(16)
    x[1] = 1.0
    y = apply_rope(x.expand(12, 16), cos, sin)[5]
    theta = 5 * 10000 ** (-2 / 16)
    assert torch.allclose(y[[1, 9]], torch.tensor([math.cos(theta), math.sin(theta)]), atol=1e-6)


def test_bf16_autocast_and_checkpointing():
    model = tiny_encoder()
    clip = video()
    with torch.no_grad():
        ref = model(clip)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(clip)
            low_masked = model(clip, masks=torch.arange(10).expand(2, -1))
    assert torch.isfinite(low.float()).all() and low_masked.shape == (2, 10, 64)
    assert (low.float() - ref).abs().max() < 0.15
    # activation checkpointing changes memory, not values or gradients
    ckpt = tiny_encoder(checkpointing=True).train()
    plain = tiny_encoder().train()
    ckpt(clip).square().mean().backward()
    plain(clip).square().mean().backward()
    for (name, a), (_, b) in zip(ckpt.named_parameters(), plain.named_parameters()):
        assert torch.allclose(a.grad, b.grad, atol=1e-6), name


def test_sincos_absolute_variant():
    pos = torch.tensor([[1, 2, 3]])
    emb = sincos_3d(pos, 64)[0]
    assert emb.shape == (64,)
    # t block: channels [0, 32) = sin(t * w_i), cos(t * w_i) with w_i = 10000^(-i/16)
    assert math.isclose(emb[1].item(), math.sin(1 * 10000 ** (-1 / 16)), abs_tol=1e-6)
    assert math.isclose(emb[16].item(), math.cos(1.0), abs_tol=1e-6)
    # h block [32, 48) and w block [48, 64), each with w_i = 10000^(-i/8)
    assert math.isclose(emb[33].item(), math.sin(2 * 10000 ** (-1 / 8)), abs_tol=1e-6)
    assert math.isclose(emb[48].item(), math.sin(3.0), abs_tol=1e-6)
    model = tiny_encoder(use_rope=False)
    clip = video()
    with torch.no_grad():
        perm = torch.randperm(64, generator=torch.Generator().manual_seed(7)).expand(2, -1)
        full = model(clip)
        assert torch.allclose(model(clip, masks=perm), full[:, perm[0]], atol=1e-5)


# ----------------------------------------------------------------------------- weights


def _hf_model(tmp_path, square: int = 64):
    from transformers import VJEPA2Config, VJEPA2Model

    config = VJEPA2Config(
        crop_size=square, frames_per_clip=4, hidden_size=64, num_hidden_layers=2, num_attention_heads=4,
        pred_hidden_size=32, pred_num_attention_heads=4, pred_num_hidden_layers=1, pred_num_mask_tokens=2,
    )  # fmt: skip
    torch.manual_seed(0)
    hf = VJEPA2Model(config).eval()
    with torch.no_grad():
        for p in hf.parameters():
            p.normal_(0.0, 0.05).add_(1.0 if p.ndim == 1 and p.shape[0] == 64 else 0.0)
    hf.save_pretrained(tmp_path)
    return hf


def test_hf_parity_on_square_input(tmp_path):
    hf = _hf_model(tmp_path)
    base = EncoderConfig(img_height=64, img_width=64, frames=4)
    model = load_hf_encoder(tmp_path, base).eval()
    assert (model.cfg.dim, model.cfg.depth, model.cfg.heads, model.cfg.img_width) == (64, 2, 4, 64)
    clip = video(h=64, w=64)
    with torch.no_grad():
        ref = hf(pixel_values_videos=clip.transpose(1, 2), skip_predictor=True).last_hidden_state
        ours = model(clip)
        assert ours.shape == ref.shape == (2, 32, 64)
        assert (ours - ref).abs().max() < 1e-5
        # on a non-square clip the reference decodes positions with a square grid, so the two disagree
        wide = video(h=64, w=128)
        ref_wide = hf(pixel_values_videos=wide.transpose(1, 2), skip_predictor=True).last_hidden_state
        assert (model(wide) - ref_wide).abs().max() > 1e-3

    # the same weights as pytorch_model.bin load identically
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "config.json").write_text((tmp_path / "config.json").read_text())
    torch.save(hf.state_dict(), bin_dir / "pytorch_model.bin")
    again = load_pretrained_encoder(bin_dir, base)
    for (name, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), name


def test_hf_loading_fails_loudly(tmp_path):
    from safetensors.torch import load_file, save_file

    _hf_model(tmp_path)
    state = load_file(str(tmp_path / "model.safetensors"))
    extra = dict(state, **{"encoder.layer.0.attention.rotary.weight": torch.zeros(3)})
    save_file(extra, str(tmp_path / "model.safetensors"))
    with pytest.raises(
        DawnDataError, match=r"unexpected keys \[encoder\.layer\.0\.attention\.rotary\.weight"
    ):
        load_hf_encoder(tmp_path)
    del state["encoder.layer.1.mlp.fc2.bias"]
    save_file(state, str(tmp_path / "model.safetensors"))
    with pytest.raises(DawnDataError, match=r"missing keys \[blocks\.1\.mlp\.fc2\.bias\]"):
        load_hf_encoder(tmp_path)


def _official_checkpoint(tmp_path, student: VJEPA2Encoder, teacher: VJEPA2Encoder):
    path = tmp_path / "vjepa2.pt"
    torch.save(
        {
            "encoder": {f"module.backbone.{k}": v for k, v in student.state_dict().items()},
            "target_encoder": {f"backbone.{k}": v for k, v in teacher.state_dict().items()}
            | {"module.backbone.pos_embed": torch.zeros(1, 64, 64)},
            "predictor": {"module.backbone.predictor_embed.weight": torch.zeros(4, 64)},
            "epoch": 10,
        },
        path,
    )
    return path


def test_official_checkpoint_encoder_and_target_encoder(tmp_path):
    student, teacher = tiny_encoder(seed=1), tiny_encoder(seed=2)
    path = _official_checkpoint(tmp_path, student, teacher)
    cfg = EncoderConfig(**TINY)
    for which, source in (("encoder", student), ("target_encoder", teacher)):
        loaded = load_official_encoder(path, cfg, which=which)
        for (name, a), (_, b) in zip(loaded.state_dict().items(), source.state_dict().items()):
            assert torch.equal(a, b), (which, name)
    clip = video()
    with torch.no_grad():
        assert torch.allclose(load_pretrained_encoder(path, cfg, "encoder").eval()(clip), student(clip))


def test_official_checkpoint_fails_loudly(tmp_path):
    model = tiny_encoder()
    cfg = EncoderConfig(**TINY)
    state = {f"module.backbone.{k}": v for k, v in model.state_dict().items()}
    missing = dict(state)
    del missing["module.backbone.blocks.0.attn.qkv.weight"]
    torch.save({"encoder": missing}, tmp_path / "missing.pt")
    with pytest.raises(DawnDataError, match=r"missing keys \[blocks\.0\.attn\.qkv\.weight\]") as err:
        load_official_encoder(tmp_path / "missing.pt", cfg, which="encoder")
    assert "missing.pt" in str(err.value)
    torch.save(
        {"encoder": state | {"module.backbone.blocks.0.ls1.gamma": torch.ones(64)}}, tmp_path / "extra.pt"
    )
    with pytest.raises(DawnDataError, match=r"unexpected keys \[blocks\.0\.ls1\.gamma\]"):
        load_official_encoder(tmp_path / "extra.pt", cfg, which="encoder")
    with pytest.raises(DawnDataError, match=r"no 'target_encoder' entry; top-level keys are \[encoder\]"):
        load_official_encoder(tmp_path / "extra.pt", cfg)
    torch.save({"encoder": state}, tmp_path / "ok.pt")
    wide = r"shape mismatches \[.*blocks\.0\.attn\.qkv\.weight: file \(192, 64\) vs model \(288, 96\)"
    with pytest.raises(DawnDataError, match=wide):
        load_official_encoder(tmp_path / "ok.pt", EncoderConfig(**{**TINY, "dim": 96, "heads": 4}), "encoder")


# ----------------------------------------------------------------------------- EMA teacher


def test_ema_teacher_update_and_no_gradients():
    student = tiny_encoder()
    teacher = make_teacher(student)
    assert teacher is not student and not teacher.training
    assert all(not p.requires_grad for p in teacher.parameters())
    assert all(p.requires_grad for p in student.parameters())
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    with torch.no_grad():
        for p in student.parameters():
            p.add_(torch.randn_like(p))
    ema_update(teacher, student, momentum=0.9)
    for name, p in student.named_parameters():
        expected = 0.9 * before[name] + 0.1 * p.detach()
        assert torch.allclose(teacher.state_dict()[name], expected, atol=1e-6), name
        assert not torch.allclose(teacher.state_dict()[name], before[name])
    # the student learns, the teacher takes no gradient
    clip = video(b=1)
    (student(clip).sum() + teacher(clip).sum()).backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert all(p.grad is not None for p in student.parameters())
    assert not teacher(clip).requires_grad
    with pytest.raises(ValueError, match="parameters differ"):
        ema_update(teacher, tiny_encoder(depth=1), momentum=0.99)


def test_momentum_schedule():
    assert momentum_schedule(0, 100) == pytest.approx(0.996)
    assert momentum_schedule(50, 100) == pytest.approx(0.9975)
    assert momentum_schedule(100, 100) == pytest.approx(0.999)
    assert momentum_schedule(500, 100) == pytest.approx(0.999)
    assert momentum_schedule(10, 20, start=0.5, end=1.0) == pytest.approx(0.75)
