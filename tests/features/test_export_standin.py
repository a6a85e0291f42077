"""The pure-PyTorch deform_conv2d stand-in used to export ALIKED (runs only where torch is installed)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from app.features.export.standin import deform_conv2d  # noqa: E402 (imports torch: after the importorskip)


def _bilinear_zero(image: np.ndarray, y: float, x: float) -> np.ndarray:
    """torchvision's bilinear_interpolate: 0 outside (-1, H) x (-1, W), missing corners read 0."""
    channels, height, width = image.shape
    if y <= -1 or y >= height or x <= -1 or x >= width:
        return np.zeros(channels)
    y0, x0 = int(np.floor(y)), int(np.floor(x))
    out = np.zeros(channels)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < height and 0 <= xx < width:
                out += wy * wx * image[:, yy, xx]
    return out


def _naive_deform_conv(x, offset, weight, bias, padding):
    """Direct evaluation of the torchvision definition (stride 1, dilation 1, one offset group)."""
    channels = x.shape[1]
    out_c, _, kh, kw = weight.shape
    out_h, out_w = offset.shape[-2:]
    out = np.zeros((out_c, out_h, out_w))
    for i in range(out_h):
        for j in range(out_w):
            column = []
            for ki in range(kh):
                for kj in range(kw):
                    k = ki * kw + kj
                    y = i - padding + ki + offset[0, 2 * k, i, j]
                    xx = j - padding + kj + offset[0, 2 * k + 1, i, j]
                    column.append(_bilinear_zero(x[0], y, xx))
            column = np.stack(column, 1)  # (C, K)
            out[:, i, j] = np.einsum("ock,ck->o", weight.reshape(out_c, channels, kh * kw), column) + bias
    return out


def test_matches_the_torchvision_definition():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 3, 7, 9))
    weight = rng.normal(size=(4, 3, 3, 3))
    bias = rng.normal(size=4)
    offset = rng.uniform(-2.5, 2.5, size=(1, 18, 7, 9))  # fractional, some taps land outside the image
    expected = _naive_deform_conv(x, offset, weight, bias, padding=1)
    got = deform_conv2d(
        torch.tensor(x), torch.tensor(offset), torch.tensor(weight), torch.tensor(bias), padding=(1, 1)
    )
    np.testing.assert_allclose(got[0].numpy(), expected, atol=1e-9)


def test_zero_offsets_equal_a_plain_convolution():
    rng = np.random.default_rng(1)
    x = torch.tensor(rng.normal(size=(2, 5, 12, 10)), dtype=torch.float32)
    weight = torch.tensor(rng.normal(size=(6, 5, 3, 3)), dtype=torch.float32)
    offset = torch.zeros(2, 18, 12, 10)
    got = deform_conv2d(x, offset, weight, None, padding=(1, 1))
    expected = torch.nn.functional.conv2d(x, weight, padding=1)
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)
