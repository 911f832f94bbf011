"""Reconstruction losses: MS-SSIM (the paper's) and MSE.

`ms_ssim` computes what `pytorch_msssim.ms_ssim` computes (Wang et al. 2003: 5 scales, weights
(0.0448, 0.2856, 0.3001, 0.2363, 0.1333), an 11-tap Gaussian of sigma 1.5, K = (0.01, 0.03)), faster on
CPU, where the reference spends most of a training step in 1x11 depthwise convolutions:

- The separable Gaussian is two matrix products with precomputed band matrices, `B_h @ X @ B_w^T`
  (BLAS GEMMs instead of memory-bound convolutions). Each band is cut into diagonal blocks of about
  `_BLOCK` outputs, so the products skip most of the band's zeros.
- On the four finer scales only the contrast-structure term `cs` enters MS-SSIM; its gradient is
  written by hand (`_ContrastStructure`): three transposed blurs and a few in-place passes, where autograd
  would keep and revisit some twenty full-size maps. The variances only enter as s_xx + s_yy, so
  E[x^2] + E[y^2] is one blur: four blurs forward instead of five.

Smaller frames get fewer scales (`msssim_scales`: as many as keep the coarsest scale larger than the
window, 3 at 64 px, 4 at 128 px, 5 at 256 px), with the first weights renormalised to sum to one
(`msssim_weights`). The test suite pins the value and the gradient against pytorch_msssim.
"""

from __future__ import annotations

import enum
import functools
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
WIN_SIZE = 11
WIN_SIGMA = 1.5
K1, K2 = 0.01, 0.03
_PAD = WIN_SIZE - 1  # a 'valid' blur shortens each side by this much
_BLOCK = 32  # outputs per diagonal block of a band matrix (fastest of 32..256 on the 2-core Xeon)


class Loss(enum.StrEnum):
    MSSSIM = "msssim"
    MSE = "mse"


def gaussian_window(size: int = WIN_SIZE, sigma: float = WIN_SIGMA) -> Tensor:
    """The normalised 1-D Gaussian, computed as pytorch_msssim computes it (float32, centred)."""
    coords = torch.arange(size, dtype=torch.float32) - size // 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    return g / g.sum()


@functools.lru_cache(maxsize=64)
def _band(n_out: int, transpose: bool, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(n_out, n_out + 10): row i holds the window at columns i..i+10; contiguous, or its transpose."""
    band = torch.zeros(n_out, n_out + _PAD)
    rows = torch.arange(n_out)[:, None]
    band[rows, rows + torch.arange(WIN_SIZE)[None, :]] = gaussian_window()
    return (band.T if transpose else band).contiguous().to(device=device, dtype=dtype)


@functools.lru_cache(maxsize=64)
def _blocks(n_out: int) -> tuple[tuple[int, int], ...]:
    """Output ranges [start, end) of the diagonal blocks; a block reads inputs start..end+10."""
    count = max(1, n_out // _BLOCK)
    size = -(-n_out // count)
    return tuple((s, min(s + size, n_out)) for s in range(0, n_out, size))


def _blur_cols(x: Tensor) -> Tensor:
    """'Valid' Gaussian along the last axis: (..., W) -> (..., W - 10)."""
    d, dev = x.dtype, x.device
    parts = [x[..., s : e + _PAD] @ _band(e - s, True, d, dev) for s, e in _blocks(x.shape[-1] - _PAD)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)


def _blur_rows(x: Tensor) -> Tensor:
    """'Valid' Gaussian along the second-last axis: (..., H, W) -> (..., H - 10, W)."""
    d, dev = x.dtype, x.device
    parts = [_band(e - s, False, d, dev) @ x[..., s : e + _PAD, :] for s, e in _blocks(x.shape[-2] - _PAD)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-2)


def _blur_cols_t(g: Tensor) -> Tensor:
    """The adjoint of `_blur_cols`: (..., W') -> (..., W' + 10)."""
    blocks = _blocks(g.shape[-1])
    if len(blocks) == 1:
        return g @ _band(g.shape[-1], False, g.dtype, g.device)
    # neighbouring blocks overlap by 10 inputs: accumulate (faster than joining the blocks)
    out = g.new_zeros(*g.shape[:-1], g.shape[-1] + _PAD)
    for s, e in blocks:
        out[..., s : e + _PAD] += g[..., s:e] @ _band(e - s, False, g.dtype, g.device)
    return out


def _blur_rows_t(g: Tensor) -> Tensor:
    """The adjoint of `_blur_rows`: (..., H', W) -> (..., H' + 10, W)."""
    blocks = _blocks(g.shape[-2])
    if len(blocks) == 1:
        return _band(g.shape[-2], True, g.dtype, g.device) @ g
    out = g.new_zeros(*g.shape[:-2], g.shape[-2] + _PAD, g.shape[-1])
    for s, e in blocks:
        out[..., s : e + _PAD, :] += _band(e - s, True, g.dtype, g.device) @ g[..., s:e, :]
    return out


def gaussian_blur(x: Tensor) -> Tensor:
    """Separable 'valid' 11-tap Gaussian: (..., H, W) -> (..., H - 10, W - 10)."""
    return _blur_rows(_blur_cols(x))


def _gaussian_blur_t(g: Tensor) -> Tensor:
    """The adjoint of `gaussian_blur`: (..., H', W') -> (..., H' + 10, W' + 10)."""
    return _blur_cols_t(_blur_rows_t(g))


class _ContrastStructure(torch.autograd.Function):
    """Mean contrast-structure term per (N, C) image, cs = (2 s_xy + C2) / (s_xx + s_yy + C2).

    y is the target and gets no gradient. With B = s_xx + s_yy + C2 and u = 2 dL/dcs / (B * pixels):
    dL/dE[xy] = u, dL/dE[xx] = -cs u / 2, dL/dmu_x = cs u mu_x - u mu_y; each moment map's gradient
    goes back through the adjoint blur, and E[x^2], E[xy] bring the factors 2x and y. The maps are
    updated in place (each pass over a full-size map costs about as much as a blur).
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, y: Tensor, c2: float) -> Tensor:
        mu_x, mu_y = gaussian_blur(x), gaussian_blur(y)
        # s_xx and s_yy only enter as their sum: one blur of x^2 + y^2 instead of two
        denom = gaussian_blur(torch.mul(x, x).addcmul_(y, y))
        denom.addcmul_(mu_x, mu_x, value=-1.0).addcmul_(mu_y, mu_y, value=-1.0).add_(c2)
        cs = gaussian_blur(x * y).addcmul_(mu_x, mu_y, value=-1.0).mul_(2.0).add_(c2).div_(denom)
        ctx.save_for_backward(x, y, mu_x, mu_y, denom, cs)
        return cs.mean((-2, -1))  # (N, C)

    @staticmethod
    def backward(ctx: Any, grad_cs: Tensor) -> tuple[Tensor, None, None]:
        x, y, mu_x, mu_y, denom, cs = ctx.saved_tensors  # used once: updated in place below
        pixels = denom.shape[-1] * denom.shape[-2]
        u = torch.div(grad_cs[..., None, None] * (2.0 / pixels), denom)  # dL/dE[xy]
        g_xx = cs.mul_(u)  # -2 dL/dE[xx]
        g_mu = mu_x.mul_(g_xx).addcmul_(mu_y, u, value=-1.0)  # dL/dmu_x
        grad = _gaussian_blur_t(g_mu)
        grad.addcmul_(_gaussian_blur_t(u), y)
        grad.addcmul_(_gaussian_blur_t(g_xx), x, value=-1.0)
        return grad, None, None


def _ssim(x: Tensor, y: Tensor, c1: float, c2: float) -> Tensor:
    """Mean SSIM per (N, C) image (the coarsest scale only: small, so plain autograd)."""
    mu_x, mu_y = gaussian_blur(x), gaussian_blur(y)
    s_sum = gaussian_blur(x * x + y * y) - mu_x * mu_x - mu_y * mu_y  # s_xx + s_yy
    s_xy = gaussian_blur(x * y) - mu_x * mu_y
    cs = (2 * s_xy + c2) / (s_sum + c2)
    luminance = (2 * mu_x * mu_y + c1) / (mu_x * mu_x + mu_y * mu_y + c1)
    return (luminance * cs).mean((-2, -1))


def msssim_scales(side: int) -> int:
    """Scales MS-SSIM can use on frames of this (smaller) side: the most, up to the paper's 5, whose
    coarsest scale (side / 2**(scales-1)) is still larger than the 11-px window's 10 px of padding."""
    scales = len(MS_SSIM_WEIGHTS)
    while scales > 1 and side <= _PAD * 2 ** (scales - 1):
        scales -= 1
    if side <= _PAD:
        raise ValueError(f"ms_ssim needs images larger than {_PAD} px, got a side of {side}")
    return scales


def msssim_weights(scales: int) -> tuple[float, ...]:
    """The paper's weights, the first `scales` of them renormalised to sum to one (all 5: as published)."""
    if not 1 <= scales <= len(MS_SSIM_WEIGHTS):
        raise ValueError(f"ms_ssim has 1 to {len(MS_SSIM_WEIGHTS)} scales, got {scales}")
    if scales == len(MS_SSIM_WEIGHTS):
        return MS_SSIM_WEIGHTS
    first = MS_SSIM_WEIGHTS[:scales]
    return tuple(w / sum(first) for w in first)


def ms_ssim(x: Tensor, y: Tensor, data_range: float = 1.0, scales: int | None = None) -> Tensor:
    """Mean MS-SSIM of (N, C, H, W) predictions `x` against targets `y` (no gradient to `y`), over
    `scales` scales (None: as many as the size allows, see `msssim_scales`)."""
    return ms_ssim_each(x, y, data_range, scales).mean()


def ms_ssim_each(x: Tensor, y: Tensor, data_range: float = 1.0, scales: int | None = None) -> Tensor:
    """(N,) MS-SSIM of each image of `x` against its target in `y` (mean over channels)."""
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"ms_ssim needs two (N, C, H, W) tensors of one shape, got {x.shape}, {y.shape}")
    levels = msssim_scales(min(x.shape[-2:])) if scales is None else scales
    weights_used = msssim_weights(levels)
    if min(x.shape[-2:]) <= _PAD * 2 ** (levels - 1):
        raise ValueError(
            f"ms_ssim with {levels} scales needs images larger than {_PAD * 2 ** (levels - 1)} px, got {x.shape}"
        )
    c1, c2 = (K1 * data_range) ** 2, (K2 * data_range) ** 2
    y = y.detach()
    terms: list[Tensor] = []
    for _ in range(levels - 1):
        cs: Tensor = _ContrastStructure.apply(x, y, c2)  # type: ignore[no-untyped-call]
        terms.append(torch.relu(cs))
        padding = [s % 2 for s in x.shape[2:]]
        x = F.avg_pool2d(x, kernel_size=2, padding=padding)
        y = F.avg_pool2d(y, kernel_size=2, padding=padding)
    terms.append(torch.relu(_ssim(x, y, c1, c2)))
    weights = x.new_tensor(weights_used)
    return torch.prod(torch.stack(terms) ** weights[:, None, None], dim=0).mean(
        dim=1
    )  # (levels, N, C) -> (N,)


def reconstruction_loss(kind: Loss, predicted: Tensor, target: Tensor) -> Tensor:
    """1 - MS-SSIM (as many scales as the size allows) or the mean squared error, of frames in [0, 1]."""
    if kind is Loss.MSSSIM:
        return 1.0 - ms_ssim(predicted, target, data_range=1.0)
    return F.mse_loss(predicted, target)
