"""The UVTA policy end to end (tiny config), the full config's size, and the weight EMA."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from torch import nn

from uvta.training.config import ModelConfig, load_config
from uvta.training.ema import EMA, ema_decay
from uvta.training.model import UVTAPolicy, hold_last_valid, masked_mse

TINY = load_config("tiny").model


def make_batch(cfg: ModelConfig, b: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random batch in the data side's contract, the last 3 steps of sample 0 padded."""
    g = torch.Generator().manual_seed(seed)
    s, h = cfg.image_size, cfg.horizon
    mask = torch.ones(b, h, dtype=torch.bool)
    mask[0, -3:] = False
    return {
        "image": torch.randint(0, 256, (b, 3, s, s), dtype=torch.uint8, generator=g),
        "tactile": torch.rand(b, cfg.tactile_dim, generator=g) * 2 - 1,
        "action": torch.rand(b, h, cfg.action_dim, generator=g) * 2 - 1,
        "action_mask": mask,
        "tactile_target": torch.rand(b, h, cfg.tactile_dim, generator=g) * 2 - 1,
        "tactile_mask": mask.clone(),
        "proprio": torch.rand(b, cfg.proprio_dim, generator=g) * 2 - 1,
        "embodiment": torch.tensor([0, 1] * (b // 2) + [0] * (b % 2), dtype=torch.long),
    }


def tiny(**changes: object) -> UVTAPolicy:
    torch.manual_seed(0)
    return UVTAPolicy(dataclasses.replace(TINY, **changes))


def fixed_loss(model: UVTAPolicy, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return model.loss(batch, generator=torch.Generator().manual_seed(123))


@pytest.fixture(scope="module")
def full() -> UVTAPolicy:
    torch.manual_seed(0)
    return UVTAPolicy(load_config("full").model)


def test_full_config_sizes_and_one_forward(full: UVTAPolicy) -> None:
    counts = full.parameter_counts()
    print(f"\nfull UVTA parameters: {counts}")
    assert 21.6e6 < counts["vision"] < 21.8e6  # ViT-S/8
    assert counts["tactile_head"] == (404 * 512 + 512) + (512 * 320 + 320)
    assert counts["total"] == counts["vision"] + counts["unet"] + counts["tactile_head"]
    assert 60e6 < counts["unet"] < 80e6
    assert full.cfg.condition_dim == 404
    with torch.no_grad():
        out = full.loss(make_batch(full.cfg, b=1))
    assert set(out) == {"loss", "wrist", "hand", "tactile"}
    assert all(torch.isfinite(v) for v in out.values())


def test_tiny_shapes_end_to_end() -> None:
    model = tiny()
    batch = make_batch(TINY)
    assert model.encode(batch["image"], batch["tactile"]).shape == (4, 84)
    out = model(batch)
    assert set(out) == {"loss", "wrist", "hand", "tactile"} and out["loss"].dim() == 0
    parts = 0.5 * out["wrist"] + 0.5 * out["hand"] + 0.2 * out["tactile"]
    torch.testing.assert_close(out["loss"].detach(), parts)
    model.eval()
    chunk = model.sample(
        batch["image"], batch["tactile"], generator=torch.Generator().manual_seed(0)
    )
    assert chunk.shape == (4, 16, 31) and chunk.abs().max() <= 1.0 + 1e-5
    assert model.predict_tactile(batch["image"], batch["tactile"]).shape == (4, 16, 20)
    counts = model.parameter_counts()
    print(f"\ntiny UVTA parameters: {counts}")
    assert counts["total"] < 5e6


def test_loss_falls_on_a_fixed_batch() -> None:
    model = tiny()
    batch = make_batch(TINY, b=8)
    before = fixed_loss(model, batch)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for _ in range(25):
        opt.zero_grad()
        model.loss(batch)["loss"].backward()
        opt.step()
    after = fixed_loss(model, batch)
    # same noise and steps before and after; eps-prediction falls slowly (about 1.22 -> 1.08
    # here), the tactile regression quickly (about 0.38 -> 0.27)
    assert after["loss"] < 0.93 * before["loss"], (before, after)
    assert after["tactile"] < 0.85 * before["tactile"], (before, after)


@pytest.mark.timeout(300)
def test_a_clean_sample_model_learns_to_sample_its_batch() -> None:
    # The cpu recipe's prediction type on a fixed batch: the loss is the clean chunk's error,
    # and after a short fit the DDIM-sampled chunks land near the batch's own actions (each
    # sample has its own image, so the condition tells them apart), far nearer than chance.
    model = tiny(prediction_type="sample")
    batch = make_batch(TINY, b=4)
    batch["action_mask"][:] = True
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    for _ in range(80):
        opt.zero_grad()
        model.loss(batch)["loss"].backward()
        opt.step()
    model.eval()
    gen = torch.Generator().manual_seed(0)
    chunk = model.sample(batch["image"], batch["tactile"], generator=gen)
    err = float((chunk - batch["action"]).square().mean())
    chance = float((batch["action"] - batch["action"].roll(1, 0)).square().mean())
    assert err < 0.4 * chance, (err, chance)


def test_sampling_is_deterministic_given_a_seed() -> None:
    model = tiny().eval()
    batch = make_batch(TINY, b=2)

    def draw(seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        return model.sample(batch["image"], batch["tactile"], generator=g)

    torch.testing.assert_close(draw(7), draw(7), rtol=0, atol=0)
    assert not torch.allclose(draw(7), draw(8))


def test_padded_steps_do_not_count() -> None:
    model = tiny()
    batch = make_batch(TINY)
    base = fixed_loss(model, batch)
    changed = dict(batch)
    changed["action"] = batch["action"].clone()
    changed["action"][0, -3:] = 50.0
    changed["tactile_target"] = batch["tactile_target"].clone()
    changed["tactile_target"][0, -3:] = -50.0
    for key, value in fixed_loss(model, changed).items():
        torch.testing.assert_close(value, base[key], rtol=0, atol=0, msg=key)
    real = dict(batch)
    real["tactile_target"] = batch["tactile_target"].clone()
    real["tactile_target"][0, 0] = -50.0
    assert fixed_loss(model, real)["tactile"] > base["tactile"]


def test_masked_helpers() -> None:
    pred = torch.zeros(1, 3, 2)
    target = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [9.0, 9.0]]])
    mask = torch.tensor([[True, True, False]])
    assert masked_mse(pred, target, mask).item() == pytest.approx((1 + 4) / 2)
    held = hold_last_valid(target, mask)
    torch.testing.assert_close(held[0, 2], target[0, 1])
    torch.testing.assert_close(held[0, :2], target[0, :2])


def test_vision_only_ignores_touch_and_has_no_head() -> None:
    model = tiny(use_tactile_input=False, use_tactile_head=False).eval()
    assert model.cfg.condition_dim == 64 and model.tactile_head is None
    assert model.parameter_counts()["tactile_head"] == 0
    batch = make_batch(TINY, b=2)
    assert model.encode(batch["image"], batch["tactile"]).shape == (2, 64)
    a = model.sample(batch["image"], batch["tactile"], generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(0)
    b = model.sample(batch["image"], torch.zeros_like(batch["tactile"]), generator=g)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    out = model.loss(batch)
    assert out["tactile"].item() == 0.0
    torch.testing.assert_close(out["loss"].detach(), 0.5 * out["wrist"] + 0.5 * out["hand"])
    with pytest.raises(RuntimeError):
        model.predict_tactile(batch["image"], batch["tactile"])


def test_without_tactile_prediction_keeps_touch_input() -> None:
    model = tiny(use_tactile_head=False)
    assert model.cfg.condition_dim == 84 and model.tactile_head is None


def test_proprio_widens_the_condition() -> None:
    model = tiny(use_proprio=True)
    assert model.cfg.condition_dim == 106
    batch = make_batch(TINY, b=2)
    assert model.encode(batch["image"], batch["tactile"], batch["proprio"]).shape == (2, 106)
    assert model.sample(batch["image"], batch["tactile"], batch["proprio"]).shape == (2, 16, 31)
    with pytest.raises(ValueError, match="proprio"):
        model.encode(batch["image"], batch["tactile"])


def test_tactile_loss_reaches_the_encoder_not_the_unet() -> None:
    model = tiny()
    batch = make_batch(TINY, b=2)
    grads = torch.autograd.grad(
        _tactile_part(model, batch), list(model.parameters()), allow_unused=True
    )
    named = dict(zip([n for n, _ in model.named_parameters()], grads, strict=True))
    assert any(
        g is not None and g.abs().sum() > 0 for n, g in named.items() if n.startswith("vision")
    )
    assert all(g is None for n, g in named.items() if n.startswith("unet"))
    # the head's weights never change a sampled action chunk
    model.eval()
    g = torch.Generator()
    before = model.sample(batch["image"], batch["tactile"], generator=g.manual_seed(0))
    with torch.no_grad():
        for p in model.tactile_head.parameters():
            p.add_(1.0)
    after = model.sample(batch["image"], batch["tactile"], generator=g.manual_seed(0))
    torch.testing.assert_close(before, after, rtol=0, atol=0)


def _tactile_part(model: UVTAPolicy, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    cond = model.encode(batch["image"], batch["tactile"])
    pred = model.tactile_head(cond).view(-1, 16, 20)
    return masked_mse(pred, batch["tactile_target"], batch["tactile_mask"])


def test_image_contract_is_checked() -> None:
    model = tiny()
    batch = make_batch(TINY, b=1)
    with pytest.raises(TypeError, match="uint8"):
        model.encode(batch["image"].float(), batch["tactile"])
    with pytest.raises(ValueError, match="64"):
        model.encode(batch["image"][:, :, :32], batch["tactile"])


def test_ema_decay_schedule() -> None:
    assert ema_decay(0) == 0.0 and ema_decay(1) == 0.0
    assert ema_decay(2) == pytest.approx(1 - 2**-0.75)
    assert ema_decay(101, power=0.75) == pytest.approx(1 - 101**-0.75)
    assert ema_decay(10**7) == 0.9999
    assert ema_decay(5, min_decay=0.9) == 0.9
    assert ema_decay(11, update_after_step=10) == 0.0
    assert ema_decay(12, update_after_step=10) == pytest.approx(1 - 2**-0.75)


def test_ema_update_and_exact_resume() -> None:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2))
    ema = EMA(net, power=0.75)
    expected = net[0].weight.detach().clone()
    for step in range(5):
        with torch.no_grad():
            net[0].weight.add_(1.0)
        net(torch.randn(4, 3))  # moves the BatchNorm running stats
        d = ema.decay()
        assert d == ema_decay(step)
        ema.update(net)
        expected = d * expected + (1 - d) * net[0].weight.detach()
        torch.testing.assert_close(ema.model[0].weight, expected)
        torch.testing.assert_close(ema.model[1].running_mean, net[1].running_mean)
    assert ema.model[1].num_batches_tracked == net[1].num_batches_tracked
    assert not any(p.requires_grad for p in ema.model.parameters())

    resumed = EMA(net, power=0.75)
    resumed.load_state_dict(ema.state_dict())
    for e in (ema, resumed):
        e.update(net)
    assert resumed.step == ema.step == 6
    for a, b in zip(
        ema.model.state_dict().values(), resumed.model.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="settings"):
        EMA(net, power=0.5).load_state_dict(ema.state_dict())


def test_bf16_autocast_and_safetensors_round_trip(tmp_path: Path) -> None:
    from safetensors.torch import load_file, save_file

    model = tiny()
    batch = make_batch(TINY, b=2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model.loss(batch)
    assert out["loss"].dtype == torch.float32 and torch.isfinite(out["loss"])
    out["loss"].backward()
    save_file(model.state_dict(), tmp_path / "weights.safetensors")
    torch.manual_seed(1)
    other = UVTAPolicy(TINY)
    assert not torch.equal(other.unet.out[-1].weight, model.unet.out[-1].weight)
    other.load_state_dict(load_file(tmp_path / "weights.safetensors"))
    for ours, theirs in zip(model.state_dict().values(), other.state_dict().values(), strict=True):
        assert torch.equal(ours, theirs)
    ema = EMA(model)
    ema.update(model)
    assert torch.equal(ema.model.unet.out[-1].weight, model.unet.out[-1].weight)
