"""The scatter export form of PAC (pac_conv2d_fold): per-pixel loop reference, the export switch, and
its ONNX graph under torch.export (Col2Im, no strided slices of x) against onnxruntime."""
from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
import torch

from softennet.nets.pac import KERNEL_FLOOR, PacConv2d, pac_conv2d_fold, pac_conv2d_unfold
from tests.test_pac import pac_loop


@pytest.mark.parametrize("k,cf,size", [(3, 2, (6, 7)), (5, 1, (5, 4)), (3, 4, (1, 1)), (1, 3, (3, 2))])
def test_fold_form_matches_per_pixel_loop(k, cf, size):
    g = torch.Generator().manual_seed(k * 10 + cf)
    x = torch.randn(2, 3, *size, generator=g, dtype=torch.float64)
    f = torch.randn(2, cf, *size, generator=g, dtype=torch.float64) * 0.7
    w = torch.randn(4, 3, k, k, generator=g, dtype=torch.float64)
    b = torch.randn(4, generator=g, dtype=torch.float64)
    ref = pac_loop(x.numpy(), f.numpy(), w.numpy(), b.numpy())
    np.testing.assert_allclose(pac_conv2d_fold(x, f, w, b).numpy(), ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(pac_conv2d_fold(x, f, w, None).numpy(), ref - b.numpy()[None, :, None, None],
                               atol=1e-9, rtol=0)


def test_fold_form_floors_the_kernel_and_has_gradients():
    x = torch.randn(1, 2, 5, 5, dtype=torch.float64, requires_grad=True)
    f = torch.arange(25.0, dtype=torch.float64).view(1, 1, 5, 5) * 10.0  # every off-centre kernel < floor
    w = torch.randn(3, 2, 3, 3, dtype=torch.float64)
    assert np.exp(-0.5 * 100.0) < KERNEL_FLOOR
    torch.testing.assert_close(pac_conv2d_fold(x, f, w), torch.nn.functional.conv2d(x, w[:, :, 1:2, 1:2]))
    f2 = (0.5 * torch.randn(1, 3, 4, 5, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(pac_conv2d_fold, (x[:, :, :4], f2, w.requires_grad_(), None), eps=1e-6,
                                    atol=1e-5)


def test_torch_export_records_the_fold_form(tmp_path):
    """Under torch.export the layer exports through Col2Im with no per-offset slice of x, and
    onnxruntime reproduces PyTorch at batch sizes other than the traced one."""
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(3)
    m = PacConv2d(16, 16, 3).eval()

    class Wrap(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.pac = m

        def forward(self, x, f):
            return self.pac(x, 0.5 * f)

    x, f = torch.randn(2, 16, 12, 10), torch.randn(2, 16, 12, 10)
    batch = torch.export.Dim("N")
    with contextlib.redirect_stdout(io.StringIO()):
        program = torch.onnx.export(Wrap().eval(), (x, f), dynamo=True, opset_version=18,
                                    dynamic_shapes=({0: batch}, {0: batch}), external_data=False)
    ops = [n.op_type for n in program.model_proto.graph.node]
    assert ops.count("Col2Im") == 1 and "Concat" in ops
    sess = ort.InferenceSession(program.model_proto.SerializeToString(), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    for n in (1, 3):
        xb, fb = torch.randn(n, 16, 12, 10), torch.randn(n, 16, 12, 10)
        (y,) = sess.run(None, {names[0]: xb.numpy(), names[1]: fb.numpy()})
        with torch.no_grad():
            ref = pac_conv2d_unfold(xb, 0.5 * fb, m.weight, m.bias)
        np.testing.assert_allclose(y, ref.numpy(), atol=2e-5, rtol=0)
