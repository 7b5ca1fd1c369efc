"""The inference benchmark in quick mode (its own file: it takes minutes; see test_benchmarks.py)."""


def test_inference_benchmark_runs_in_quick_mode(quick_benchmarks):
    inference = quick_benchmarks("inference")["benchmarks"]["inference"]
    engines = {r["engine"] for r in inference["rows"]}
    assert engines == {"resnet18 eager", "torch eager", "onnxruntime fp32", "onnxruntime int8",
                       "onnxruntime fp32, no spinning"}
    assert {r["size"] for r in inference["rows"]} == {"64x64"}  # quick: the small size only
    for row in inference["rows"]:
        assert row["ms_median"] > 0 and row["gflops"] > 0 and row["x_resnet18"] > 0
    details = inference["details"]["64x64"]
    assert details["parity_passed"] and details["parity_depth_max_rel_err"] <= 1e-4
    assert details["gflops"]["softennet"] > details["gflops"]["resnet18"] > 0
    assert details["profile_fp32_ms_by_part"] and "Conv" in details["profile_fp32_ms_by_op"]
    forms = details["pac_forms"]
    assert [(r["level"], r["channels"], r["size"]) for r in forms] == [
        (4, 256, "4x4"), (3, 128, "8x8"), (2, 64, "16x16"), (1, 32, "32x32"), (0, 16, "64x64")]
    assert all(r["deformconv_both_ms"] > 0 and r["tap_matmul_gflop_per_s"] > 0 for r in forms)
    assert all(r["export_form_profile_ms"] > 0 for r in forms)  # every level has pathways in the profile
    assert set(inference["checks"]) == {"fp32_x_resnet18_64", "fp32_speedup_over_eager_64",
                                        "int8_speedup_over_fp32_64"}


def test_deformconv_with_zero_offsets_and_kernel_mask_is_pac():
    """The equivalence the benchmark's DeformConv row relies on: onnxruntime's DeformConv, zero offsets,
    mask = PAC's kernel maps, equals PAC (the explicit-unfold reference) on an odd-sized map."""
    import numpy as np
    import torch

    from benchmarks.pac_graphs import deformconv_pac_model
    from softennet.nets.pac import _kernel_maps_rows, pac_conv2d_unfold
    from softennet.deployment.onnxrt import make_session

    torch.manual_seed(0)
    c, h, w = 8, 11, 13
    x, g = torch.randn(1, c, h, w), torch.randn(1, 5, h, w) * 0.7
    weight, bias = torch.randn(c, c, 3, 3) * 0.2, torch.randn(c)
    mask = _kernel_maps_rows(g, 3)  # (1, 9, H, W), tap dy * 3 + dx
    session = make_session(deformconv_pac_model(weight.numpy(), bias.numpy(), mask.numpy()).SerializeToString(), 1)
    got = session.run(None, {"x": x.numpy()})[0]
    want = pac_conv2d_unfold(x, g, weight, bias).numpy()
    assert got.shape == (1, c, h, w)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
