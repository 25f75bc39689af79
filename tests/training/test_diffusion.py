"""DDPM noising and the DDIM sampler."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from uvta.training.diffusion import NoiseSchedule, ddim_timesteps, make_betas


def test_cosine_schedule() -> None:
    betas = make_betas("squaredcos_cap_v2", 50)
    assert betas.shape == (50,) and betas.max() == pytest.approx(0.999)
    ab = torch.cumprod(1 - betas, 0)
    assert (ab[1:] < ab[:-1]).all()
    expected = math.cos((1 / 50 + 0.008) / 1.008 * math.pi / 2) ** 2 / math.cos(
        0.008 / 1.008 * math.pi / 2) ** 2  # fmt: skip
    assert ab[0].item() == pytest.approx(expected)
    assert ab[-1] < 1e-5  # the last training step is (almost) pure noise


def test_ddim_timesteps_start_at_the_last_training_step() -> None:
    ts = ddim_timesteps(50, 16)
    assert len(ts) == 16 and ts[0] == 49 and ts[-1] == 0
    assert all(a > b for a, b in itertools.pairwise(ts))
    # "leading" spacing (step ratio 50 // 16 = 3 from 0) would start at 45
    assert max(i * (50 // 16) for i in range(16)) == 45
    assert ddim_timesteps(50, 50) == list(range(49, -1, -1))
    assert ddim_timesteps(50, 1) == [49]
    with pytest.raises(ValueError):
        ddim_timesteps(50, 51)


def test_add_noise_formula() -> None:
    s = NoiseSchedule("squaredcos_cap_v2", 50)
    x0, eps = torch.randn(3, 16, 31), torch.randn(3, 16, 31)
    k = torch.tensor([0, 20, 49])
    xk = s.add_noise(x0, eps, k)
    for i in range(3):
        ab = s.alpha_bar[k[i]].float()
        torch.testing.assert_close(xk[i], ab.sqrt() * x0[i] + (1 - ab).sqrt() * eps[i])


def test_steps_are_uniform_over_all_levels() -> None:
    s = NoiseSchedule("squaredcos_cap_v2", 50)
    k = s.sample_steps(20000, torch.device("cpu"), torch.Generator().manual_seed(0))
    counts = torch.bincount(k, minlength=50)
    assert k.min() == 0 and k.max() == 49 and counts.min() > 300


def test_ddim_is_deterministic_given_a_generator() -> None:
    s = NoiseSchedule("squaredcos_cap_v2", 50)

    def denoise(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return 0.5 * x + 0.01 * k[:, None, None]

    def run(seed: int) -> torch.Tensor:
        return s.ddim_sample(
            denoise, (2, 16, 31), 16, generator=torch.Generator().manual_seed(seed)
        )

    torch.testing.assert_close(run(3), run(3), rtol=0, atol=0)
    assert not torch.allclose(run(3), run(4))


def test_ddim_with_an_exact_denoiser_recovers_the_data_and_visits_the_steps() -> None:
    s = NoiseSchedule("squaredcos_cap_v2", 50)
    target = torch.rand(2, 16, 31) * 1.6 - 0.8
    seen: list[int] = []

    def oracle(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        seen.append(int(k[0]))
        ab = s.alpha_bar[k].float().view(-1, 1, 1)
        return (x - ab.sqrt() * target) / (1 - ab).sqrt()

    out = s.ddim_sample(oracle, target.shape, 16, generator=torch.Generator().manual_seed(0))
    assert seen == ddim_timesteps(50, 16) and seen[0] == 49
    torch.testing.assert_close(out, target, rtol=1e-4, atol=1e-4)


def test_ddim_of_a_clean_sample_model_recovers_the_data() -> None:
    # A model of prediction type "sample" that knows the data returns it at every level; the
    # last DDIM step lands on the clean level (alpha_bar = 1), so the result is the data.
    s = NoiseSchedule("squaredcos_cap_v2", 50)
    target = torch.rand(2, 16, 31) * 1.6 - 0.8
    out = s.ddim_sample(lambda x, k: target.clone(), target.shape, 16,
                        generator=torch.Generator().manual_seed(0),
                        prediction_type="sample")  # fmt: skip
    torch.testing.assert_close(out, target, rtol=1e-5, atol=1e-5)


def test_a_clean_sample_model_is_clipped_and_the_noise_follows_from_it() -> None:
    # One DDIM step by hand (Song et al., Eq. 12 with eta = 0): the clean estimate is clipped
    # to [-1, 1], the noise estimate is the one that explains x_k from that clipped estimate.
    s = NoiseSchedule("squaredcos_cap_v2", 50)
    g = torch.Generator().manual_seed(4)
    x = torch.randn((1, 16, 31), generator=torch.Generator().manual_seed(4))
    wild = torch.full((1, 16, 31), 3.0)
    out = s.ddim_sample(lambda xk, k: wild, (1, 16, 31), 1, generator=g, prediction_type="sample")
    # One step from level 49 straight to the clean level: the result is the clipped estimate.
    torch.testing.assert_close(out, torch.ones_like(x))
    ts = ddim_timesteps(50, 2)
    a_t, a_prev = s.alpha_bar[ts[0]].float(), s.alpha_bar[ts[1]].float()
    x0 = torch.ones_like(x)
    eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
    first = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
    seen: list[torch.Tensor] = []

    def model(xk: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        seen.append(xk.clone())
        return wild

    s.ddim_sample(model, (1, 16, 31), 2, generator=torch.Generator().manual_seed(4),
                  prediction_type="sample")  # fmt: skip
    torch.testing.assert_close(seen[1], first)


def test_training_targets_follow_the_prediction_type() -> None:
    s = NoiseSchedule("squaredcos_cap_v2", 50)
    x0, eps = torch.zeros(2, 3), torch.ones(2, 3)
    assert torch.equal(s.target(x0, eps, "epsilon"), eps)
    assert torch.equal(s.target(x0, eps, "sample"), x0)
    with pytest.raises(ValueError, match="prediction type"):
        s.target(x0, eps, "v_prediction")
    with pytest.raises(ValueError, match="prediction type"):
        s.ddim_sample(lambda x, k: x, (1, 2, 3), 4, prediction_type="v")
