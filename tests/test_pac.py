"""PAC: against an explicit per-pixel loop, the conv limit, gradients, autocast, and ONNX export."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from softennet.nets import pac_cpu
from softennet.nets.pac import KERNEL_FLOOR, PacConv2d, pac_conv2d, pac_conv2d_slices, pac_conv2d_unfold
from benchmarks.bench_pac import saved_bytes

FORMS = {"fused": pac_conv2d, "slices": pac_conv2d_slices, "unfold": pac_conv2d_unfold}
needs_kernel = pytest.mark.skipif(pac_cpu.kernel() is None, reason="the fused PAC CPU kernel cannot be built here")


@pytest.fixture(params=["kernel", "kernel-1-row-tiles", "eager-columns", "eager-taps"])
def strategy(request, monkeypatch):
    """Run a test with each implementation of ``pac_conv2d``: the fused CPU kernel (with its usual
    tiles, and with one image row per tile, so that every tile border and shared gradient row is
    exercised), and the eager form with each of its strategies (all slices in one GEMM / offset by
    offset), which CUDA and machines without a compiler use."""
    import softennet.nets.pac as pac

    if request.param.startswith("kernel"):
        if pac_cpu.kernel() is None:
            pytest.skip("the fused PAC CPU kernel cannot be built here")
        if request.param == "kernel-1-row-tiles":
            monkeypatch.setattr(pac_cpu, "TILE_BYTES", 1)
            monkeypatch.setattr(pac_cpu, "MIN_TILE_PIXELS", 1)
    else:
        monkeypatch.setattr(pac_cpu, "available", lambda x, dtype: False)
        use = request.param == "eager-columns"
        monkeypatch.setattr(pac, "_use_columns", lambda x, k: use)
    return request.param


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
def test_matches_per_pixel_loop(k, cf, strategy):
    g = torch.Generator().manual_seed(k * 10 + cf)
    x = torch.randn(2, 3, 6, 7, generator=g, dtype=torch.float64)
    f = torch.randn(2, cf, 6, 7, generator=g, dtype=torch.float64) * 0.7
    w = torch.randn(4, 3, k, k, generator=g, dtype=torch.float64)
    b = torch.randn(4, generator=g, dtype=torch.float64)
    ref = pac_loop(x.numpy(), f.numpy(), w.numpy(), b.numpy())
    # the kernel must actually vary, otherwise this would only test a conv
    assert not np.allclose(ref, F.conv2d(x, w, b, padding=k // 2).numpy(), atol=1e-2)
    for name, form in FORMS.items():
        for grad in (False, True):  # the fused form has a separate no-grad path
            with torch.set_grad_enabled(grad):
                out = form(x.requires_grad_(grad), f, w, b)
            assert out.shape == (2, 4, 6, 7), name
            np.testing.assert_allclose(out.detach().numpy(), ref, atol=1e-5, rtol=0, err_msg=name)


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


@pytest.mark.parametrize("form", ["fused", "slices"])
def test_gradcheck_float64(form, strategy):
    if form == "slices" and strategy != "eager-columns":
        pytest.skip("the slice form has one strategy")
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 2, 3, 4, generator=g, dtype=torch.float64, requires_grad=True)
    f = (0.5 * torch.randn(2, 3, 3, 4, generator=g, dtype=torch.float64)).requires_grad_()
    w = torch.randn(3, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(FORMS[form], (x, f, w, b), eps=1e-6, atol=1e-5)


def test_fused_gradients_equal_autograd_of_slices_for_any_subset(strategy):
    """The hand-written backward against autograd through the slice form, with only some inputs
    requiring gradients (each branch of the backward), k = 5, no bias."""
    g = torch.Generator().manual_seed(11)
    base = [torch.randn(2, 3, 7, 6, generator=g), 0.4 * torch.randn(2, 2, 7, 6, generator=g),
            torch.randn(4, 3, 5, 5, generator=g)]
    for mask in [(1, 1, 1), (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 1, 1)]:
        grads = []
        for form in (pac_conv2d, pac_conv2d_slices):
            inputs = [t.clone().requires_grad_(bool(m)) for t, m in zip(base, mask)]
            out = form(*inputs, None)
            out.backward(torch.cos(torch.arange(out.numel(), dtype=out.dtype)).view_as(out))
            grads.append([t.grad for t in inputs])
        for a, b_ in zip(*grads):
            assert (a is None) == (b_ is None)
            if a is not None:
                torch.testing.assert_close(a, b_, atol=1e-4, rtol=1e-4)


def test_fused_form_saves_less_for_backward(strategy):
    """Autograd keeps k^2 slices for the slice form; the fused form keeps x, f, W and k^2 kernel maps."""
    x = torch.randn(2, 16, 32, 32, requires_grad=True)
    f = torch.randn(2, 16, 32, 32, requires_grad=True)
    w = torch.randn(16, 16, 3, 3, requires_grad=True)
    sizes = {}
    for name in ("fused", "slices"):
        sizes[name] = saved_bytes(FORMS[name], (x, f, w, None))
    act = x.numel() * x.element_size()
    assert sizes["fused"] <= 3 * act  # x, f, kernels (9/16 of x), weight
    assert sizes["slices"] >= 9 * act


def test_kernel_floor_only_drops_negligible_weights(strategy):
    # guidance so far apart that every off-centre kernel is below the floor: PAC = centre tap only
    x = torch.randn(1, 2, 5, 5)
    f = torch.arange(25.0).view(1, 1, 5, 5) * 10.0
    w = torch.randn(3, 2, 3, 3)
    centre = F.conv2d(x, w[:, :, 1:2, 1:2])
    assert math.exp(-0.5 * 100.0) < KERNEL_FLOOR
    for form in FORMS.values():
        torch.testing.assert_close(form(x, f, w, None), centre)


def _bf16_case(seed: int, batch: int = 2, channels: int = 16, size: tuple[int, int] = (20, 13)):
    g = torch.Generator().manual_seed(seed)
    m = PacConv2d(channels, channels, 3)
    with torch.no_grad():
        m.weight.copy_(0.2 * torch.randn(m.weight.shape, generator=g))
        m.bias.copy_(0.1 * torch.randn(channels, generator=g))
    x = torch.randn(batch, channels, *size, generator=g).requires_grad_()
    f = (torch.randn(batch, channels, *size, generator=g) / channels**0.5).requires_grad_()
    return m, x, f


def _forward_backward(m, x, f, autocast: bool):
    for t in (x, f, m.weight, m.bias):
        t.grad = None
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        out = m(x, f)
    gout = torch.cos(torch.arange(out.numel(), dtype=torch.float32)).view(out.shape)
    out.float().backward(gout)
    return out, [t.grad.clone() for t in (x, f, m.weight, m.bias)]


def test_autocast_bfloat16_close_to_float32(strategy):
    """bf16 autocast through PAC: the output in bf16 within bf16 rounding of the float32 result, the
    gradients in their parameters' / inputs' float32 within 2% (relative norm)."""
    m, x, f = _bf16_case(2)
    ref, ref_grads = _forward_backward(m, x, f, autocast=False)
    out, grads = _forward_backward(m, x, f, autocast=True)
    assert ref.dtype == torch.float32 and out.dtype == torch.bfloat16
    scale = ref.abs().max()
    assert (out.float() - ref).abs().max() <= 0.02 * scale
    for name, got, want in zip(("x", "guidance", "weight", "bias"), grads, ref_grads):
        assert got.dtype == torch.float32, name
        assert (got - want).norm() <= 0.02 * want.norm(), name


def test_autocast_bfloat16_inputs_already_bf16(strategy):
    """Inside a bf16 network the inputs arrive in bf16: the same result as float32 inputs, and the
    gradients come back in bf16 to those bf16 inputs."""
    m, x, f = _bf16_case(3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        from_f32 = m(x, f)
        xb, fb = x.detach().bfloat16().requires_grad_(), f.detach().bfloat16().requires_grad_()
        from_bf16 = m(xb, fb)
    torch.testing.assert_close(from_bf16.float(), from_f32.float(), atol=0.02, rtol=0.02)
    from_bf16.float().sum().backward()
    assert xb.grad.dtype == torch.bfloat16 and fb.grad.dtype == torch.bfloat16
    assert torch.isfinite(xb.grad).all() and torch.isfinite(fb.grad).all()


@needs_kernel
def test_kernel_threads_and_tiles_agree(monkeypatch):
    """The fused kernel splits images over threads and images into tiles: 1 and 2 threads, whole-image
    tiles and 1-row tiles give the same float64 result and gradients."""
    g = torch.Generator().manual_seed(9)
    inputs = [torch.randn(3, 5, 11, 7, generator=g, dtype=torch.float64),
              0.6 * torch.randn(3, 4, 11, 7, generator=g, dtype=torch.float64),
              torch.randn(6, 5, 3, 3, generator=g, dtype=torch.float64),
              torch.randn(6, generator=g, dtype=torch.float64)]
    results = []
    threads = torch.get_num_threads()
    try:
        for n_threads, tile_bytes in [(1, 1 << 20), (2, 1 << 20), (1, 1), (2, 1)]:
            torch.set_num_threads(n_threads)
            monkeypatch.setattr(pac_cpu, "TILE_BYTES", tile_bytes)
            monkeypatch.setattr(pac_cpu, "MIN_TILE_PIXELS", 1)
            leaves = [t.clone().requires_grad_() for t in inputs]
            out = pac_conv2d(*leaves)
            out.backward(torch.sin(torch.arange(out.numel(), dtype=out.dtype)).view_as(out))
            results.append([out.detach()] + [t.grad for t in leaves])
    finally:
        torch.set_num_threads(threads)
    for other in results[1:]:
        for a, b in zip(results[0], other):
            torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)


def test_torchscript_onnx_export_records_the_slice_form_and_matches_onnxruntime(tmp_path):
    """The TorchScript exporter (dynamo=False) traces the slice form (its graph has no Col2Im) with a
    dynamic batch and size; the torch.export exporter's fold form is tests/test_pac_export.py's."""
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
    onnx = pytest.importorskip("onnx")
    ops = [n.op_type for n in onnx.load(str(path)).graph.node]
    assert "Col2Im" not in ops and ops.count("Exp") == 8  # one kernel map per off-centre offset
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for shape in [(2, 16, 16), (3, 8, 12)]:
        xb = torch.randn(shape[0], 4, shape[1], shape[2])
        fb = torch.randn(shape[0], 3, shape[1], shape[2])
        (y,) = sess.run(None, {"x": xb.numpy(), "f": fb.numpy()})
        with torch.no_grad():
            ref = model(xb, fb).numpy()
        np.testing.assert_allclose(y, ref, atol=1e-5, rtol=0)


def test_kernel_can_be_switched_off(monkeypatch):
    """SOFTENNET_PAC_KERNEL=eager makes the loader decline (pac_conv2d then uses the eager form)."""
    monkeypatch.setenv(pac_cpu.ENV_SWITCH, "eager")
    assert pac_cpu.kernel.__wrapped__() is None


def test_kernel_builds_where_a_compiler_is_present():
    """The kernel tests skip where the kernel cannot be built; where a C++ compiler and ninja are
    present (as on the project's machines) it must build, so a broken source fails here."""
    import platform
    import shutil

    if platform.machine().lower() not in ("x86_64", "amd64") or not (shutil.which("c++") or shutil.which("g++")):
        pytest.skip("no x86-64 C++ toolchain here")
    try:
        from torch.utils.cpp_extension import verify_ninja_availability

        verify_ninja_availability()
    except RuntimeError:
        pytest.skip("ninja is not installed")
    assert pac_cpu.kernel() is not None


def test_kernel_source_is_copied_into_the_build_folder(tmp_path):
    """The build reads a copy of pac_cpu.cpp in its own folder (named by the content's hash), so
    another checkout of the same code reuses the library instead of rebuilding it."""
    copy = pac_cpu._stable_source(tmp_path)
    assert copy == tmp_path / "pac_cpu.cpp" and copy.read_bytes() == pac_cpu.SOURCE.read_bytes()
    stamp = copy.stat().st_mtime_ns
    assert pac_cpu._stable_source(tmp_path) == copy and copy.stat().st_mtime_ns == stamp  # not rewritten
    copy.write_text("// stale")
    assert pac_cpu._stable_source(tmp_path).read_bytes() == pac_cpu.SOURCE.read_bytes()


@needs_kernel
@pytest.mark.parametrize("dtype, compute, bias", [(torch.float32, torch.float32, True),
                                                  (torch.float64, torch.float64, False),
                                                  (torch.float32, torch.bfloat16, True)])
def test_custom_op_passes_opcheck(dtype, compute, bias):
    """softennet::pac_forward's schema, fake (shape) function, autograd registration and
    AOT-autograd tracing agree with the kernel (torch.library.opcheck)."""
    torch.manual_seed(0)
    x = torch.randn(2, 3, 5, 6, dtype=dtype, requires_grad=True)
    f = (0.5 * torch.randn(2, 2, 5, 6, dtype=dtype)).requires_grad_()
    w = torch.randn(4, 3, 3, 3, dtype=dtype, requires_grad=True)
    b = torch.randn(4, dtype=dtype, requires_grad=True) if bias else None
    torch.library.opcheck(pac_cpu.pac_forward_op, (x, f, w, b, 3, KERNEL_FLOOR, compute))


@needs_kernel
def test_pac_layer_compiles_without_graph_breaks_and_equals_eager():
    """torch.compile(fullgraph=True) of a PAC layer keeps the fused kernel in its graph (a graph
    break would raise) and gives eager's output and gradients."""
    torch.manual_seed(0)
    layer = PacConv2d(3, 4)
    x = torch.randn(2, 3, 6, 7, requires_grad=True)
    f = (0.5 * torch.randn(2, 2, 6, 7)).requires_grad_()
    compiled = torch.compile(layer, fullgraph=True)
    out_c = compiled(x, f)
    grads_c = torch.autograd.grad(out_c.square().sum(), (x, f, layer.weight, layer.bias))
    out_e = layer(x, f)
    grads_e = torch.autograd.grad(out_e.square().sum(), (x, f, layer.weight, layer.bias))
    torch.testing.assert_close(out_c, out_e, rtol=1e-6, atol=1e-6)
    for gc, ge in zip(grads_c, grads_e):
        torch.testing.assert_close(gc, ge, rtol=1e-5, atol=1e-6)
