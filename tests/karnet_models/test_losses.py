"""The fast MS-SSIM against pytorch_msssim (the maintained reference): value and gradient."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from pytorch_msssim import ms_ssim as reference_ms_ssim

from karnet_models.losses import Loss, gaussian_blur, ms_ssim, reconstruction_loss


def _pair(shape: tuple[int, ...], dtype: torch.dtype, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A smooth target and a noisy prediction of it, like a reconstruction."""
    g = torch.Generator().manual_seed(seed)
    target = F.avg_pool2d(torch.rand(shape, generator=g, dtype=torch.float64), 7, 1, 3)
    prediction = (target + 0.08 * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return prediction.to(dtype), target.to(dtype)


def _value_and_gradient(
    fn: object, prediction: torch.Tensor, target: torch.Tensor
) -> tuple[float, torch.Tensor]:
    x = prediction.clone().requires_grad_(True)
    value = fn(x, target)  # type: ignore[operator]
    value.backward()
    assert x.grad is not None
    return float(value.detach()), x.grad


def _reference(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return reference_ms_ssim(x, y, data_range=1.0)  # default weights, 5 scales, win 11, sigma 1.5


@pytest.mark.parametrize("shape", [(3, 1, 256, 256), (2, 2, 171, 200)])  # odd sides take the padded pooling
def test_fast_ms_ssim_equals_pytorch_msssim_to_1e_5_in_float32(shape: tuple[int, ...]) -> None:
    prediction, target = _pair(shape, torch.float32)
    value, grad = _value_and_gradient(ms_ssim, prediction, target)
    ref_value, ref_grad = _value_and_gradient(_reference, prediction, target)
    assert abs(value - ref_value) <= 1e-5
    assert float((grad - ref_grad).abs().max()) <= 1e-5
    # relative to the gradient's scale (per-pixel gradients of a mean are ~1e-5): both float32 results
    # differ from each other by float32 rounding only
    assert float((grad - ref_grad).abs().max()) <= 1e-4 * float(ref_grad.abs().max())


def test_fast_ms_ssim_is_the_same_function_as_pytorch_msssim_in_float64() -> None:
    prediction, target = _pair((2, 1, 256, 256), torch.float64, seed=1)
    value, grad = _value_and_gradient(ms_ssim, prediction, target)
    ref_value, ref_grad = _value_and_gradient(_reference, prediction, target)
    assert value == pytest.approx(ref_value, abs=1e-12)
    assert float((grad - ref_grad).abs().max()) <= 1e-10 * float(ref_grad.abs().max())


def test_ms_ssim_of_a_frame_with_itself_is_one_and_loss_zero() -> None:
    _, target = _pair((2, 1, 256, 256), torch.float32)
    assert float(ms_ssim(target, target)) == pytest.approx(1.0, abs=1e-6)
    assert float(reconstruction_loss(Loss.MSSSIM, target, target)) == pytest.approx(0.0, abs=1e-6)
    assert float(reconstruction_loss(Loss.MSE, target, target)) == 0.0


def test_gaussian_blur_is_the_separable_valid_convolution() -> None:
    x = torch.rand(2, 1, 200, 150, dtype=torch.float64)
    coords = torch.arange(11, dtype=torch.float64) - 5
    g = torch.exp(-(coords**2) / (2 * 1.5**2))
    g = g / g.sum()
    expected = F.conv2d(F.conv2d(x, g.view(1, 1, 11, 1)), g.view(1, 1, 1, 11))
    torch.testing.assert_close(gaussian_blur(x), expected, rtol=1e-6, atol=1e-9)


def test_ms_ssim_rejects_images_too_small_for_five_scales() -> None:
    x = torch.rand(1, 1, 128, 128)
    with pytest.raises(ValueError, match="larger than 160"):
        ms_ssim(x, x)
