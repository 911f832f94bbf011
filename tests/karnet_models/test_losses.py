"""The fast MS-SSIM against pytorch_msssim (the maintained reference): value and gradient."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from pytorch_msssim import ms_ssim as reference_ms_ssim

from karnet_models.losses import (
    MS_SSIM_WEIGHTS,
    Loss,
    gaussian_blur,
    ms_ssim,
    msssim_scales,
    msssim_weights,
    reconstruction_loss,
)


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
        ms_ssim(x, x, scales=5)


@pytest.mark.parametrize(
    ("side", "scales"), [(256, 5), (171, 5), (160, 4), (128, 4), (64, 3), (40, 2), (11, 1)]
)
def test_ms_ssim_uses_as_many_scales_as_the_side_allows(side: int, scales: int) -> None:
    assert msssim_scales(side) == scales
    with pytest.raises(ValueError, match="larger than 10 px"):
        msssim_scales(10)


def test_fewer_scales_take_the_first_paper_weights_renormalised() -> None:
    assert msssim_weights(5) == MS_SSIM_WEIGHTS  # as published (they sum to 1.0001)
    three = msssim_weights(3)
    assert sum(three) == pytest.approx(1.0)
    assert three[1] / three[0] == pytest.approx(0.2856 / 0.0448)


@pytest.mark.parametrize("scales", [3, 4])
def test_fewer_scales_equal_pytorch_msssim_with_the_same_weights(scales: int) -> None:
    # pytorch_msssim asserts a side > 160 px whatever its weights: compare at 256 px
    prediction, target = _pair((2, 1, 256, 256), torch.float32, seed=2)

    def reference(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return reference_ms_ssim(x, y, data_range=1.0, weights=list(msssim_weights(scales)))

    value, grad = _value_and_gradient(lambda x, y: ms_ssim(x, y, scales=scales), prediction, target)
    ref_value, ref_grad = _value_and_gradient(reference, prediction, target)
    assert abs(value - ref_value) <= 1e-5
    assert float((grad - ref_grad).abs().max()) <= 1e-4 * float(ref_grad.abs().max())


def _conv_ms_ssim(x: torch.Tensor, y: torch.Tensor, scales: int) -> torch.Tensor:
    """MS-SSIM written plainly with depthwise convolutions (what pytorch_msssim computes), any size."""
    coords = torch.arange(11, dtype=torch.float32) - 5
    g = torch.exp(-(coords**2) / (2 * 1.5**2))
    g = (g / g.sum()).to(x.dtype)  # the window in float32, as pytorch_msssim makes it

    def blur(z: torch.Tensor) -> torch.Tensor:
        return F.conv2d(F.conv2d(z, g.view(1, 1, 11, 1)), g.view(1, 1, 1, 11))

    c1, c2 = 0.01**2, 0.03**2
    terms = []
    for level in range(scales):
        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        cs = (2 * sxy + c2) / (sxx + syy + c2)
        if level == scales - 1:
            cs = cs * (2 * mx * my + c1) / (mx * mx + my * my + c1)
        terms.append(torch.relu(cs.mean((-2, -1))))
        x, y = F.avg_pool2d(x, 2), F.avg_pool2d(y, 2)
    weights = torch.tensor(msssim_weights(scales), dtype=x.dtype)
    return torch.prod(torch.stack(terms) ** weights[:, None, None], dim=0).mean()


@pytest.mark.parametrize(("side", "scales"), [(64, 3), (128, 4)])
def test_ms_ssim_of_small_frames_is_the_plain_convolution_formula(side: int, scales: int) -> None:
    prediction, target = _pair((3, 1, side, side), torch.float64, seed=3)
    value, grad = _value_and_gradient(ms_ssim, prediction, target)  # scales chosen from the size
    ref_value, ref_grad = _value_and_gradient(lambda x, y: _conv_ms_ssim(x, y, scales), prediction, target)
    assert value == pytest.approx(ref_value, abs=1e-12)
    assert float((grad - ref_grad).abs().max()) <= 1e-10 * float(ref_grad.abs().max())
