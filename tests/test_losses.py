"""Loss terms against hand-computed values and explicit-loop references (tiny tensors only)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from softennet.config import LossConfig
from softennet.losses import (
    TaskWeighting,
    clip_loss,
    combine_tasks,
    depth_consistency,
    l1_map,
    lumen_loss,
    masked_mean,
    normalised_inverse_depth,
    occlusion_weight,
    percentile_threshold,
    photometric_map,
    smoothness_loss,
    validity_mask,
)


# ---------------------------------------------------------------------------------------------
# reference SSIM: explicit loops, 3x3 Gaussian window (sigma 1.5), reflect padding (kornia's border)


def _ref_dssim(x: np.ndarray, y: np.ndarray, window: int = 3, kind: str = "gaussian") -> np.ndarray:
    """(C, H, W) x2 -> (C, H, W) clamp((1 - SSIM)/2, 0, 1), one pixel at a time, with a Gaussian
    (sigma 1.5, kornia's) or a box (SfMLearner / Monodepth2's) window over reflection-padded images."""
    r = window // 2
    g = np.exp(-np.arange(-r, r + 1) ** 2 / (2 * 1.5 ** 2)) if kind == "gaussian" else np.ones(window)
    g /= g.sum()
    w = np.outer(g, g)
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    C, H, W = x.shape
    out = np.zeros_like(x)
    for c in range(C):
        xp = np.pad(x[c], r, mode="reflect")
        yp = np.pad(y[c], r, mode="reflect")
        for i in range(H):
            for j in range(W):
                px, py = xp[i:i + window, j:j + window], yp[i:i + window, j:j + window]
                mx, my = (w * px).sum(), (w * py).sum()
                vx = (w * px * px).sum() - mx * mx
                vy = (w * py * py).sum() - my * my
                cxy = (w * px * py).sum() - mx * my
                ssim = (2 * mx * my + C1) * (2 * cxy + C2) / ((mx * mx + my * my + C1) * (vx + vy + C2))
                out[c, i, j] = np.clip((1 - ssim) / 2, 0, 1)
    return out


def test_l1_map_is_channel_mean_of_abs_difference():
    a = torch.zeros(1, 3, 2, 2)
    b = torch.zeros(1, 3, 2, 2)
    b[0, 0, 0, 0], b[0, 1, 0, 0], b[0, 2, 0, 0] = 0.3, -0.6, 0.9  # |.| mean = 0.6
    b[0, 2, 1, 1] = 0.3  # mean = 0.1
    got = l1_map(a, b)
    assert got.shape == (1, 1, 2, 2)
    expected = torch.tensor([[[[0.6, 0.0], [0.0, 0.1]]]])
    torch.testing.assert_close(got, expected)


def test_photometric_eta_zero_is_l1_and_eta_one_is_reference_dssim():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, 5, 6, generator=g)
    y = (x + 0.2 * torch.rand(1, 3, 5, 6, generator=g)).clamp(0, 1)
    torch.testing.assert_close(photometric_map(x, y, eta=0.0), l1_map(x, y))
    for kind in ("box", "gaussian"):
        ref = _ref_dssim(x[0].double().numpy(), y[0].double().numpy(), kind=kind).mean(0)
        got = photometric_map(x, y, eta=1.0, ssim_window=3, ssim=kind)[0, 0].double().numpy()
        np.testing.assert_allclose(got, ref, atol=2e-5)
    mixed = photometric_map(x, y, eta=0.85)
    torch.testing.assert_close(mixed, 0.85 * photometric_map(x, y, eta=1.0) + 0.15 * l1_map(x, y))
    torch.testing.assert_close(photometric_map(x, y), photometric_map(x, y, ssim="box"))  # the default


def test_box_ssim_is_skimage_uniform_window_ssim_and_monodepth2s():
    from skimage.metrics import structural_similarity

    from softennet.losses import box_ssim

    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 7, 9, generator=g, dtype=torch.float64)
    y = (x + 0.3 * torch.rand(2, 3, 7, 9, generator=g, dtype=torch.float64)).clamp(0, 1)
    got = box_ssim(x, y)
    assert got.shape == x.shape
    for b in range(2):
        for c in range(3):
            # skimage's uniform-window SSIM with population covariances; padding first with numpy's
            # "reflect" (torch's reflection) and cropping makes its border rule the same as ours
            a, d = (np.pad(t[b, c].numpy(), 1, mode="reflect") for t in (x, y))
            _, full = structural_similarity(a, d, win_size=3, gaussian_weights=False, use_sample_covariance=False,
                                            data_range=1.0, K1=0.01, K2=0.03, full=True)
            np.testing.assert_allclose(got[b, c].numpy(), full[1:-1, 1:-1], rtol=0, atol=1e-12)
    # Monodepth2's SSIM module: average pooling over ReflectionPad2d(1)-padded images
    pad, pool = nn.ReflectionPad2d(1), nn.AvgPool2d(3, 1)
    xp, yp = pad(x), pad(y)
    mx, my = pool(xp), pool(yp)
    sx, sy, sxy = pool(xp ** 2) - mx ** 2, pool(yp ** 2) - my ** 2, pool(xp * yp) - mx * my
    md = (2 * mx * my + 0.01 ** 2) * (2 * sxy + 0.03 ** 2) / ((mx ** 2 + my ** 2 + 0.01 ** 2) * (sx + sy + 0.03 ** 2))
    torch.testing.assert_close(got, md, rtol=0, atol=1e-12)


def test_box_and_gaussian_ssim_differ_by_a_few_percent_of_the_loss():
    import skimage.data

    image = torch.from_numpy(skimage.data.astronaut()).permute(2, 0, 1)[None].float() / 255
    target = F.interpolate(image, size=(64, 64), mode="area")
    synth = torch.roll(target, 1, -1)  # a one-pixel misregistration
    box = photometric_map(target, synth, ssim="box")
    gaussian = photometric_map(target, synth, ssim="gaussian")
    per_pixel = ((gaussian - box).abs().mean() / box.mean()).item()
    assert 0.015 < per_pixel < 0.045  # about 2-3% of the loss, pixel by pixel
    assert abs(gaussian.mean() / box.mean() - 1).item() < 0.02  # the frame means differ less


def test_photometric_identical_images_is_zero_and_rejects_bad_window():
    x = torch.rand(2, 3, 8, 8)
    assert photometric_map(x, x.clone()).abs().max() < 1e-5
    with pytest.raises(ValueError, match="ssim_window"):
        photometric_map(x, x, ssim_window=4)
    with pytest.raises(ValueError, match="matching shapes"):
        photometric_map(x, x[:, :, :4])
    with pytest.raises(ValueError, match="ssim: expected one of box, gaussian, got 'disk'"):
        photometric_map(x, x, ssim="disk")
    from softennet.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="loss.ssim"):
        load_config({"loss": {"ssim": "disk"}})
    with pytest.raises(ConfigError, match="loss.ssim_window.*positive odd integer"):
        load_config({"loss": {"ssim_window": 4}})
    assert LossConfig().ssim == "box" and LossConfig().ssim_window == 3


def test_compute_losses_uses_the_configured_ssim_window():
    from softennet.losses import compute_losses

    batch, T = _shift_scene(seed=5)
    B, _, H, W = batch["target"].shape
    g = torch.Generator().manual_seed(2)
    out = {"disp": [0.02 + 0.05 * torch.rand(B, 1, H >> s, W >> s, generator=g) for s in range(4)]}
    box = compute_losses(batch, out, out, T, LossConfig(), "pinhole")["photometric"]
    gaussian = compute_losses(batch, out, out, T, LossConfig(ssim="gaussian"), "pinhole")["photometric"]
    assert box.item() != gaussian.item() and gaussian.item() == pytest.approx(box.item(), rel=0.1)


def test_validity_mask_compare_and_ego():
    target = torch.zeros(1, 1, 1, 4)
    synth = torch.tensor([[[[0.1, 0.5, 0.2, 0.0]]]])  # |It - Ît|
    source = torch.tensor([[[[0.3, 0.4, 0.2, 0.0]]]])  # |It - Is|
    ego = torch.tensor([[[[1.0, 1.0, 1.0, 0.0]]]])
    # compare: 0.1<0.3 yes; 0.5<0.4 no; 0.2<0.2 no (tie); 0<0 no
    torch.testing.assert_close(validity_mask(target, synth, source, compare=True),
                               torch.tensor([[[[1.0, 0.0, 0.0, 0.0]]]]))
    torch.testing.assert_close(validity_mask(target, synth, source, ego=ego, compare=False), ego)
    torch.testing.assert_close(validity_mask(target, synth, source, ego=None, compare=False),
                               torch.ones(1, 1, 1, 4))
    synth2 = torch.tensor([[[[0.1, 0.1, 0.1, 0.1]]]])
    source2 = torch.tensor([[[[0.3, 0.3, 0.3, 0.3]]]])
    torch.testing.assert_close(validity_mask(target, synth2, source2, ego=ego), ego)
    assert not validity_mask(target, synth.requires_grad_(), source).requires_grad


def test_validity_mask_compares_channel_averages():
    target = torch.zeros(1, 3, 1, 1)
    synth = torch.tensor([0.9, 0.0, 0.0]).view(1, 3, 1, 1)  # mean 0.3
    source = torch.tensor([0.2, 0.2, 0.2]).view(1, 3, 1, 1)  # mean 0.2: source wins on average
    assert validity_mask(target, synth, source).item() == 0.0
    source = torch.tensor([0.4, 0.4, 0.4]).view(1, 3, 1, 1)
    assert validity_mask(target, synth, source).item() == 1.0


def test_clip_keeps_exactly_the_values_up_to_the_percentile():
    loss = torch.arange(1.0, 17.0).view(1, 1, 4, 4)
    mask = torch.ones_like(loss)
    # nearest rank: k = ceil(0.75 * 16) = 12 -> theta = 12
    assert percentile_threshold(loss, mask, 75.0).item() == 12.0
    clipped = clip_loss(loss, mask, 75.0)
    keep = loss <= 12
    assert torch.equal(clipped[keep], loss[keep])
    assert torch.equal(clipped[~keep], torch.full((4,), 12.0))
    # p = 100 clips nothing
    assert torch.equal(clip_loss(loss, mask, 100.0), loss)
    # over valid pixels only: valid = 1..8 -> k = ceil(0.5 * 8) = 4 -> theta = 4
    mask2 = (loss <= 8).float()
    assert percentile_threshold(loss, mask2, 50.0).item() == 4.0


def test_percentile_matches_numpy_inverted_cdf_per_image():
    g = torch.Generator().manual_seed(1)
    loss = torch.rand(3, 1, 7, 9, generator=g)
    mask = (torch.rand(3, 1, 7, 9, generator=g) > 0.4).float()
    mask[2] = 0.0  # an image without valid pixels: nothing to clip
    for p in (5.0, 50.0, 95.0, 99.9):
        theta = percentile_threshold(loss, mask, p)
        for b in range(2):
            vals = loss[b][mask[b] > 0.5].numpy()
            assert theta[b].item() == pytest.approx(float(np.percentile(vals, p, method="inverted_cdf")))
        assert math.isinf(theta[2].item())
    clipped = clip_loss(loss, mask, 95.0)
    assert torch.equal(clipped[2], loss[2])
    with pytest.raises(ValueError, match="percentile"):
        percentile_threshold(loss, mask, 0.0)


def test_clip_threshold_is_detached_but_loss_keeps_gradient():
    loss = torch.arange(1.0, 17.0).view(1, 1, 4, 4).requires_grad_()
    clipped = clip_loss(loss, torch.ones_like(loss), 75.0)
    clipped.sum().backward()
    # gradient 1 where the value passes through, 0 where it was replaced by the (constant) theta
    expected = (torch.arange(1.0, 17.0) <= 12).float().view(1, 1, 4, 4)
    torch.testing.assert_close(loss.grad, expected)


def test_depth_consistency_known_values():
    a = torch.tensor([3.0, 2.0, 1.0, 10.0]).view(1, 1, 2, 2)
    b = torch.tensor([1.0, 2.0, 3.0, 30.0]).view(1, 1, 2, 2)
    dc = depth_consistency(a, b)
    torch.testing.assert_close(dc, torch.tensor([0.5, 0.0, 0.5, 0.5]).view(1, 1, 2, 2))
    a.requires_grad_()
    mo = occlusion_weight(depth_consistency(a, b))
    assert not mo.requires_grad
    torch.testing.assert_close(mo, torch.tensor([0.5, 1.0, 0.5, 0.5]).view(1, 1, 2, 2))


def test_masked_mean_per_image_then_batch():
    x = torch.arange(8.0).view(2, 1, 2, 2)
    mask = torch.tensor([[1.0, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.0]]).view(2, 1, 2, 2)
    # image 0: mean(0, 1) = 0.5; image 1: mean(7) = 7 -> 3.75
    assert masked_mean(x, mask).item() == pytest.approx(3.75)
    # empty mask contributes 0
    assert masked_mean(x, torch.zeros_like(x)).item() == 0.0


def _ref_smoothness(depth: np.ndarray, image: np.ndarray) -> float:
    """(H, W) depth, (C, H, W) image -> explicit-loop edge-aware smoothness of D' = (1/D)/mean(1/D)."""
    inv = 1.0 / depth
    d = inv / inv.mean()
    H, W = d.shape
    sx = [abs(d[i, j] - d[i, j + 1]) * math.exp(-np.abs(image[:, i, j] - image[:, i, j + 1]).mean())
          for i in range(H) for j in range(W - 1)]
    sy = [abs(d[i, j] - d[i + 1, j]) * math.exp(-np.abs(image[:, i, j] - image[:, i + 1, j]).mean())
          for i in range(H - 1) for j in range(W)]
    return float(np.mean(sx) + np.mean(sy))


def test_smoothness_on_inverse_depth_ramp_closed_form():
    # 1/D = 1 + 0.1 j: D' steps by 0.1/mean(1/D) per column, nothing per row; flat image: weight 1
    j = torch.arange(4.0)
    inv = (1.0 + 0.1 * j).expand(4, 4)
    depth = (1.0 / inv).view(1, 1, 4, 4)
    image = torch.full((1, 3, 4, 4), 0.5)
    expected = 0.1 / inv.mean().item()
    assert smoothness_loss(depth, image).item() == pytest.approx(expected, rel=1e-5)
    # normalisation: scaling depth changes nothing
    assert smoothness_loss(depth * 7.0, image).item() == pytest.approx(expected, rel=1e-5)
    # an image edge between columns 1 and 2 of height 0.6 damps that step by exp(-0.6)
    image2 = image.clone()
    image2[..., 2:] = 1.1
    expected2 = expected * (2 + math.exp(-0.6)) / 3
    assert smoothness_loss(depth, image2).item() == pytest.approx(expected2, rel=1e-5)


def test_smoothness_matches_explicit_loop_on_random_input():
    g = torch.Generator().manual_seed(2)
    depth = 0.5 + 10 * torch.rand(1, 1, 5, 6, generator=g)
    image = torch.rand(1, 3, 5, 6, generator=g)
    assert smoothness_loss(depth, image).item() == pytest.approx(
        _ref_smoothness(depth[0, 0].numpy().astype(np.float64), image[0].numpy().astype(np.float64)), rel=1e-5)
    torch.testing.assert_close(normalised_inverse_depth(depth).mean(), torch.tensor(1.0))


def _ref_ce(logits: torch.Tensor, labels: torch.Tensor) -> float:
    """Mean over labelled pixels of -log softmax, one pixel at a time."""
    terms = []
    B, K, H, W = logits.shape
    for b in range(B):
        for i in range(H):
            for j in range(W):
                c = int(labels[b, i, j])
                if c == -1:
                    continue
                z = logits[b, :, i, j].double()
                terms.append(-(z[c] - torch.log(torch.exp(z).sum())).item())
    return float(np.mean(terms)) if terms else 0.0


def test_lumen_loss_is_sum_of_per_frame_ce_with_ignore():
    g = torch.Generator().manual_seed(3)
    lt, ls = torch.randn(2, 2, 3, 4, generator=g), torch.randn(2, 2, 3, 4, generator=g)
    yt = torch.randint(0, 2, (2, 3, 4), generator=g)
    ys = torch.randint(0, 2, (2, 3, 4), generator=g)
    yt[0, 0] = -1
    ys[:, 1:] = -1
    got = lumen_loss(lt, yt, ls, ys).item()
    assert got == pytest.approx(_ref_ce(lt, yt) + _ref_ce(ls, ys), rel=1e-5)
    assert lumen_loss(lt, yt).item() == pytest.approx(_ref_ce(lt, yt), rel=1e-5)
    # a frame without labels adds 0 (no NaN from 0/0)
    none = torch.full_like(ys, -1)
    assert lumen_loss(lt, yt, ls, none).item() == pytest.approx(_ref_ce(lt, yt), rel=1e-5)


def test_lumen_loss_rejects_bad_labels():
    logits = torch.zeros(1, 2, 2, 2)
    with pytest.raises(ValueError, match="values must be -1"):
        lumen_loss(logits, torch.tensor([[[0, 2], [1, 0]]]))
    with pytest.raises(ValueError, match="labels: expected shape"):
        lumen_loss(logits, torch.zeros(1, 3, 2, dtype=torch.long))


# ---------------------------------------------------------------------------------------------
# task weighting


def _paper_form(ld: float, ll: float, g1: float, g2: float) -> float:
    return ld / (2 * g1 ** 2) + ll / (2 * g2 ** 2) + math.log(1 + g1) + math.log(1 + g2)


@pytest.mark.parametrize("rho", [(0.0, 0.0), (-2.5, 1.7), (0.3, -0.9), (2.99, -2.99)])
def test_task_weighting_equals_paper_form(rho):
    w = TaskWeighting(rho_clamp=3.0)
    with torch.no_grad():
        w.rho.copy_(torch.tensor(rho))
    ld, ll = torch.tensor(0.37), torch.tensor(1.9)
    got = w(ld, ll).item()
    g1, g2 = math.exp(rho[0]), math.exp(rho[1])
    assert got == pytest.approx(_paper_form(0.37, 1.9, g1, g2), rel=1e-5)
    torch.testing.assert_close(w.g, torch.tensor([g1, g2]))


def test_task_weighting_init_dtype_and_gradient_matches_paper_form():
    w = TaskWeighting()
    assert w.rho.dtype == torch.float32 and torch.equal(w.rho.detach(), torch.zeros(2))
    with torch.no_grad():
        w.rho.copy_(torch.tensor([0.4, -0.7]))
    ld, ll = torch.tensor(0.8), torch.tensor(0.2)
    w(ld, ll).backward()
    # d/drho of the paper form with g = e^rho: (-L/g^3 + 1/(1+g)) * g
    for i, L in enumerate((0.8, 0.2)):
        g = math.exp(w.rho[i].item())
        assert w.rho.grad[i].item() == pytest.approx((-L / g ** 3 + 1 / (1 + g)) * g, rel=1e-5)


@pytest.mark.parametrize("value", [0.0, 1e30])
def test_task_weighting_stays_finite_for_extreme_losses(value):
    w = TaskWeighting(rho_clamp=3.0)
    opt = torch.optim.SGD(w.parameters(), lr=10.0)
    for _ in range(5):
        ld = torch.tensor(value, requires_grad=True)
        total = w(ld, torch.tensor(0.5))
        opt.zero_grad()
        total.backward()
        assert torch.isfinite(total) and torch.isfinite(w.rho.grad).all() and torch.isfinite(ld.grad)
        opt.step()
        assert torch.isfinite(w.rho).all()
    w(torch.tensor(value), torch.tensor(0.5))  # the forward projects rho back into the box
    assert w.rho.abs().max().item() <= 3.0 + 1e-6
    # a zero loss drives rho1 to the lower bound, a huge one to the upper bound
    assert w.rho[0].item() == pytest.approx(-3.0 if value == 0.0 else 3.0)


def test_task_weighting_clamp_projects_and_can_come_back():
    w = TaskWeighting(rho_clamp=3.0)
    with torch.no_grad():
        w.rho.copy_(torch.tensor([10.0, -10.0]))
    total = w(torch.tensor(0.1), torch.tensor(100.0))
    assert torch.equal(w.rho.detach(), torch.tensor([3.0, -3.0]))
    total.backward()
    # at the bound the gradient still flows, pointing back inside: rho1 wants down, rho2 wants up
    assert w.rho.grad[0].item() > 0 and w.rho.grad[1].item() < 0
    with pytest.raises(ValueError, match="rho_clamp"):
        TaskWeighting(rho_clamp=0.0)


def test_combine_tasks_fixed_single_and_learned():
    ld, ll = torch.tensor(2.0), torch.tensor(3.0)
    fixed = LossConfig(weighting="fixed", w_depth=0.4, w_lumen=0.6)
    assert combine_tasks(ld, ll, fixed).item() == pytest.approx(0.4 * 2 + 0.6 * 3)
    learned = LossConfig(weighting="learned")
    assert combine_tasks(ld, None, learned).item() == 2.0  # single task: unweighted
    assert combine_tasks(None, ll, fixed).item() == 3.0
    w = TaskWeighting()
    assert combine_tasks(ld, ll, learned, w).item() == pytest.approx(_paper_form(2, 3, 1, 1), rel=1e-6)
    with pytest.raises(ValueError, match="TaskWeighting"):
        combine_tasks(ld, ll, learned, None)


# ---------------------------------------------------------------------------------------------
# compute_losses: geometry, switches, a real model


def _disp_for_depth(depth: float, min_depth: float = 0.1, max_depth: float = 20.0) -> float:
    return (1.0 / depth - 1.0 / max_depth) / (1.0 / min_depth - 1.0 / max_depth)


def _shift_scene(B: int = 2, H: int = 32, W: int = 32, shift: int = 2, depth: float = 10.0, seed: int = 0):
    """A fronto-parallel plane at ``depth`` cm seen by a 90-deg pinhole (fx = W/2) that moves along x
    by ``shift * depth / fx`` cm: the target is the source shifted ``shift`` pixels, exactly."""
    from softennet.geometry.cameras import make_cam

    g = torch.Generator().manual_seed(seed)
    wide = F.interpolate(torch.rand(B, 3, H // 2, (W + shift) // 2, generator=g), size=(H, W + shift),
                         mode="bilinear", align_corners=False)
    source = wide[..., :W].contiguous()
    target = wide[..., shift:shift + W].contiguous()  # I_t(u) = I_s(u + shift)
    fx = W / 2
    cam = make_cam(fx, fx, (W - 1) / 2, (H - 1) / 2).expand(B, 6).clone()
    T = torch.eye(4).expand(B, 4, 4).clone()
    T[:, 0, 3] = shift * depth / fx  # P_s = P_t + t  ->  u_s = u_t + fx t_x / z
    labels = torch.randint(0, 2, (B, H, W), generator=g)
    batch = {"target": target, "source": source, "cam": cam, "T_t2s": T, "has_pose": torch.ones(B, dtype=torch.bool),
             "lumen_target": labels, "lumen_source": labels.flip(-1)}
    return batch, T


def _const_outputs(B, H, W, depth, lumen=True, requires_grad=False):
    d = _disp_for_depth(depth)
    disp = [torch.full((B, 1, H >> s, W >> s), d, requires_grad=requires_grad) for s in range(4)]
    out = {"disp": disp}
    if lumen:
        out["lumen_logits"] = torch.zeros(B, 2, H, W, requires_grad=requires_grad)
    return out


def test_compute_losses_correct_depth_beats_wrong_depth():
    from softennet.losses import compute_losses

    cfg = LossConfig(weighting="fixed", clip=False)
    batch, T = _shift_scene(depth=10.0)
    B, _, H, W = batch["target"].shape
    right = compute_losses(batch, _const_outputs(B, H, W, 10.0), _const_outputs(B, H, W, 10.0), T, cfg, "pinhole")
    wrong = compute_losses(batch, _const_outputs(B, H, W, 4.0), _const_outputs(B, H, W, 4.0), T, cfg, "pinhole")
    assert right["photometric"].item() < 0.2 * wrong["photometric"].item()
    # a constant depth is perfectly consistent with itself after a pure x-translation, and flat
    assert right["consistency"].item() == pytest.approx(0.0, abs=1e-5)
    assert right["smoothness"].item() == pytest.approx(0.0, abs=1e-6)
    # the validity mask drops the columns that leave the source image (u + 2 > W - 1)
    assert right["valid_fraction"].item() <= (W - 2) / W + 1e-6
    # lumen: zero logits give log 2 per frame
    assert right["lumen"].item() == pytest.approx(2 * math.log(2), rel=1e-5)


def test_compute_losses_total_is_the_weighted_sum_of_its_terms():
    from softennet.losses import compute_losses

    batch, T = _shift_scene(depth=10.0, seed=1)
    B, _, H, W = batch["target"].shape
    g = torch.Generator().manual_seed(5)
    mk = lambda: {"disp": [0.02 + 0.05 * torch.rand(B, 1, H >> s, W >> s, generator=g) for s in range(4)],
                  "lumen_logits": torch.randn(B, 2, H, W, generator=g)}
    out_t, out_s = mk(), mk()
    fixed = LossConfig(weighting="fixed", w_depth=0.7, w_lumen=0.3)
    res = compute_losses(batch, out_t, out_s, T, fixed, "pinhole")
    s1, s2, s3 = fixed.sigma
    depth = s1 * res["photometric"] + s2 * res["consistency"] + s3 * res["smoothness"]
    torch.testing.assert_close(res["depth"], depth)
    torch.testing.assert_close(res["total"], 0.7 * res["depth"] + 0.3 * res["lumen"])
    assert res["consistency"].item() > 0 and res["smoothness"].item() > 0
    assert "g1" not in res
    w = TaskWeighting()
    with torch.no_grad():
        w.rho.copy_(torch.tensor([-0.5, 0.8]))
    learned = compute_losses(batch, out_t, out_s, T, LossConfig(weighting="learned"), "pinhole", weighting=w)
    g1, g2 = math.exp(-0.5), math.exp(0.8)
    assert learned["total"].item() == pytest.approx(
        _paper_form(learned["depth"].item(), learned["lumen"].item(), g1, g2), rel=1e-5)
    assert learned["g1"].item() == pytest.approx(g1, rel=1e-6) and learned["g2"].item() == pytest.approx(g2, rel=1e-6)


@pytest.mark.parametrize("switch,term", [("consistency", "consistency"), ("smoothness", "smoothness")])
def test_each_switch_removes_its_term(switch, term):
    from softennet.losses import compute_losses

    batch, T = _shift_scene(seed=2)
    B, _, H, W = batch["target"].shape
    g = torch.Generator().manual_seed(6)
    out_t = {"disp": [0.02 + 0.05 * torch.rand(B, 1, H >> s, W >> s, generator=g) for s in range(4)]}
    out_s = {"disp": [0.02 + 0.05 * torch.rand(B, 1, H >> s, W >> s, generator=g) for s in range(4)]}
    on = compute_losses(batch, out_t, out_s, T, LossConfig(), "pinhole")
    off = compute_losses(batch, out_t, out_s, T, LossConfig(**{switch: False}), "pinhole")
    assert term in on and term not in off
    sigma = dict(consistency=0.5, smoothness=0.001)[term]
    torch.testing.assert_close(off["total"], on["total"] - sigma * on[term])
    assert "lumen" not in on and torch.equal(on["total"], on["depth"])  # depth only: unweighted


def test_mask_clip_and_occlusion_switches_change_the_photometric_term():
    from softennet.losses import compute_losses

    batch, T = _shift_scene(seed=3)
    B, _, H, W = batch["target"].shape
    g = torch.Generator().manual_seed(7)
    out_t = {"disp": [0.02 + 0.05 * torch.rand(B, 1, H >> s, W >> s, generator=g) for s in range(4)]}
    out_s = {"disp": [0.02 + 0.05 * torch.rand(B, 1, H >> s, W >> s, generator=g) for s in range(4)]}
    run = lambda **kw: compute_losses(batch, out_t, out_s, T, LossConfig(**kw), "pinhole")
    base = run()
    no_mask = run(validity_mask=False, ego_mask=False)
    assert no_mask["valid_fraction"].item() == 1.0 and base["valid_fraction"].item() < 1.0
    # clipping can only lower each pixel's loss; occlusion weights in [0, 1] too
    assert run(clip=False)["photometric"].item() > base["photometric"].item()
    assert run(occlusion_weight=False)["photometric"].item() > base["photometric"].item()
    # with every switch off the photometric term is the plain mean of L_v over all pixels
    bare = run(validity_mask=False, ego_mask=False, clip=False, occlusion_weight=False, consistency=False,
               smoothness=False)
    from softennet.geometry.depth import disp_to_depth
    from softennet.geometry.warp import view_synthesis

    ref = 0.0
    for s in range(4):
        d = F.interpolate(out_t["disp"][s], size=(H, W), mode="bilinear", align_corners=False)
        synth = view_synthesis(batch["source"], disp_to_depth(d, 0.1, 20.0), T, batch["cam"], "pinhole")["image"]
        ref += photometric_map(batch["target"], synth).mean().item() / 4
    assert bare["photometric"].item() == pytest.approx(ref, rel=1e-5)
    assert set(bare) == {"photometric", "valid_fraction", "depth", "total"}


def test_compute_losses_with_a_real_model_backpropagates_finite_gradients():
    from softennet.config import ModelConfig
    from softennet.losses import compute_losses
    from softennet.nets.softennet import SoftEnNet

    torch.manual_seed(0)
    model = SoftEnNet.from_config(ModelConfig(tasks=["depth", "lumen"], pathway="pac"))
    batch, _ = _shift_scene(B=2, H=32, W=32, seed=4)  # B = 2: batch norm needs > 1 value at 1x1
    both = model(torch.cat([batch["target"], batch["source"]]))
    out_t = {k: ([d[:2] for d in v] if isinstance(v, list) else v[:2]) for k, v in both.items()}
    out_s = {k: ([d[2:] for d in v] if isinstance(v, list) else v[2:]) for k, v in both.items()}
    T = model.pose(batch["target"], batch["source"])
    w = TaskWeighting()
    res = compute_losses(batch, out_t, out_s, T, LossConfig(), "pinhole", weighting=w, model_cfg=ModelConfig())
    assert {"total", "depth", "lumen", "photometric", "consistency", "smoothness", "g1", "g2"} <= set(res)
    assert all(torch.isfinite(v).all() for v in res.values())
    assert all(not v.requires_grad for k, v in res.items() if k != "total")
    res["total"].backward()
    assert w.rho.grad is not None and torch.isfinite(w.rho.grad).all()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(gr).all() for gr in grads)
    assert model.pose_decoder is not None and any(p.grad is not None for p in model.pose_decoder.parameters())


def test_compute_losses_rejects_inconsistent_inputs():
    from softennet.losses import compute_losses

    batch, T = _shift_scene()
    B, _, H, W = batch["target"].shape
    out = _const_outputs(B, H, W, 10.0)
    with pytest.raises(ValueError, match="T_t2s"):
        compute_losses(batch, out, out, None, LossConfig(), "pinhole", weighting=TaskWeighting())
    with pytest.raises(ValueError, match="only one of"):
        compute_losses(batch, out, {"disp": out["disp"]}, T, LossConfig(), "pinhole", weighting=TaskWeighting())
    with pytest.raises(ValueError, match="TaskWeighting"):
        compute_losses(batch, out, out, T, LossConfig(weighting="learned"), "pinhole")
