"""The FiLM-conditioned 1-D temporal U-Net."""

from __future__ import annotations

import torch

from uvta.training.unet1d import ConditionalUnet1D, StepEmbedding


def _unet(widths: tuple[int, ...] = (32, 64, 128)) -> ConditionalUnet1D:
    torch.manual_seed(0)
    return ConditionalUnet1D(channels=31, cond_dim=84, widths=widths, step_dim=32)


def test_shapes() -> None:
    for widths, horizon in [((32, 64, 128), 16), ((32, 64), 8), ((32,), 5)]:
        net = _unet(widths)
        x = torch.randn(3, horizon, 31)
        out = net(x, torch.tensor([0, 10, 49]), torch.randn(3, 84))
        assert out.shape == x.shape


def test_structure_matches_the_reference_layout() -> None:
    net = _unet()
    assert len(net.down) == 3 and len(net.mid) == 2 and len(net.up) == 2
    # the up path's first block takes the coarser skip joined to the current features
    assert net.up[0][0].first.conv.in_channels == 2 * 128
    assert net.up[1][0].first.conv.in_channels == 2 * 64
    assert net.out[-1].out_channels == 31


def test_condition_and_step_change_the_output() -> None:
    net = _unet().eval()
    x = torch.randn(2, 16, 31)
    cond = torch.randn(2, 84)
    k = torch.tensor([5, 5])
    base = net(x, k, cond)
    assert not torch.allclose(base, net(x, k, cond + 1.0))
    assert not torch.allclose(base, net(x, torch.tensor([40, 40]), cond))
    # samples in a batch do not interact
    alone = net(x[:1], k[:1], cond[:1])
    torch.testing.assert_close(alone, base[:1], rtol=1e-5, atol=1e-5)


def test_every_parameter_gets_a_gradient() -> None:
    net = _unet()
    out = net(torch.randn(2, 16, 31), torch.tensor([1, 30]), torch.randn(2, 84))
    out.square().mean().backward()
    unused = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.any()]
    assert not unused


def test_step_embedding() -> None:
    emb = StepEmbedding(32)
    out = emb(torch.arange(50))
    assert out.shape == (50, 32)
    assert not torch.allclose(out[0], out[49])
