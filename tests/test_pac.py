"""PAC: against an explicit per-pixel loop, the conv limit, gradients, and ONNX export."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from softennet.nets.pac import PacConv2d, pac_conv2d, pac_conv2d_unfold


def pac_loop(x: np.ndarray, f: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """out[n, o, i] = sum_j exp(-0.5 |f_i - f_j|^2) W[o, :, p_i - p_j] . x_j + b[o], zero padding."""
    B, C, H, W = x.shape
    O, _, k, _ = w.shape
    r = k // 2
    out = np.zeros((B, O, H, W))
    for n in range(B):
        for y in range(H):
            for xx in range(W):
                acc = b.astype(np.float64).copy()
                for dy in range(-r, r + 1):
                    for dx in range(-r, r + 1):
                        yy, xj = y + dy, xx + dx
                        if not (0 <= yy < H and 0 <= xj < W):
                            continue  # zero-padded x contributes nothing
                        kern = math.exp(-0.5 * float(((f[n, :, y, xx] - f[n, :, yy, xj]) ** 2).sum()))
                        acc += kern * (w[:, :, dy + r, dx + r] @ x[n, :, yy, xj])
                out[n, :, y, xx] = acc
    return out


@pytest.mark.parametrize("k,cf", [(3, 2), (5, 1), (3, 4)])
def test_matches_per_pixel_loop(k, cf):
    g = torch.Generator().manual_seed(k * 10 + cf)
    x = torch.randn(2, 3, 6, 7, generator=g, dtype=torch.float64)
    f = torch.randn(2, cf, 6, 7, generator=g, dtype=torch.float64) * 0.7
    w = torch.randn(4, 3, k, k, generator=g, dtype=torch.float64)
    b = torch.randn(4, generator=g, dtype=torch.float64)
    ref = pac_loop(x.numpy(), f.numpy(), w.numpy(), b.numpy())
    # the kernel must actually vary, otherwise this would only test a conv
    assert not np.allclose(ref, F.conv2d(x, w, b, padding=k // 2).numpy(), atol=1e-2)
    out = pac_conv2d(x, f, w, b)
    assert out.shape == (2, 4, 6, 7)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-5, rtol=0)
    np.testing.assert_allclose(pac_conv2d_unfold(x, f, w, b).numpy(), ref, atol=1e-5, rtol=0)


def test_float32_module_matches_loop():
    torch.manual_seed(0)
    m = PacConv2d(3, 5, 3)
    x = torch.randn(1, 3, 5, 5)
    f = torch.randn(1, 2, 5, 5)
    ref = pac_loop(x.double().numpy(), f.double().numpy(), m.weight.detach().double().numpy(),
                   m.bias.detach().double().numpy())
    np.testing.assert_allclose(m(x, f).detach().numpy(), ref, atol=1e-5, rtol=0)


def test_small_guidance_is_conv():
    torch.manual_seed(1)
    m = PacConv2d(4, 6, 3)
    x = torch.randn(2, 4, 9, 8)
    f = torch.randn(2, 3, 9, 8)
    conv = F.conv2d(x, m.weight, m.bias, padding=1)
    np.testing.assert_allclose(m(x, f * 1e-6).detach().numpy(), conv.detach().numpy(), atol=1e-5)
    # and with real guidance it is not a conv
    assert (m(x, f) - conv).abs().max() > 1e-2


def test_init_and_shapes_like_conv2d():
    torch.manual_seed(3)
    conv = torch.nn.Conv2d(8, 16, 3)
    torch.manual_seed(3)
    pac = PacConv2d(8, 16, 3)
    assert pac.weight.shape == conv.weight.shape and pac.bias.shape == conv.bias.shape
    torch.testing.assert_close(pac.weight, conv.weight)
    torch.testing.assert_close(pac.bias, conv.bias)


def test_bad_inputs_raise_clear_errors():
    m = PacConv2d(3, 4, 3)
    with pytest.raises(ValueError, match="guidance .* must match x"):
        m(torch.randn(1, 3, 8, 8), torch.randn(1, 2, 8, 7))
    with pytest.raises(ValueError, match=r"weight must be \(C_out, 5, k, k\)"):
        m(torch.randn(1, 5, 8, 8), torch.randn(1, 2, 8, 8))
    with pytest.raises(ValueError, match="odd"):
        PacConv2d(3, 4, 2)


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(5)
    x = torch.randn(1, 2, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    f = (0.5 * torch.randn(1, 2, 4, 5, generator=g, dtype=torch.float64)).requires_grad_()
    w = torch.randn(3, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(pac_conv2d, (x, f, w, b), eps=1e-6, atol=1e-5)


def test_onnx_export_matches_onnxruntime(tmp_path):
    ort = pytest.importorskip("onnxruntime")

    class Wrap(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.pac = PacConv2d(4, 5, 3)

        def forward(self, x, f):
            return self.pac(x, f)

    torch.manual_seed(7)
    model = Wrap().eval()
    x = torch.randn(2, 4, 16, 16)
    f = torch.randn(2, 3, 16, 16)
    path = tmp_path / "pac.onnx"
    torch.onnx.export(model, (x, f), str(path), dynamo=False, opset_version=17,
                      input_names=["x", "f"], output_names=["y"],
                      dynamic_axes={"x": {0: "b", 2: "h", 3: "w"}, "f": {0: "b", 2: "h", 3: "w"}})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for shape in [(2, 16, 16), (3, 8, 12)]:
        xb = torch.randn(shape[0], 4, shape[1], shape[2])
        fb = torch.randn(shape[0], 3, shape[1], shape[2])
        (y,) = sess.run(None, {"x": xb.numpy(), "f": fb.numpy()})
        with torch.no_grad():
            ref = model(xb, fb).numpy()
        np.testing.assert_allclose(y, ref, atol=1e-5, rtol=0)
