"""View synthesis against analytic scenes: a textured plane seen from two known poses."""

import pytest
import torch

from softennet.geometry import cameras as C
from softennet.geometry import pose as P
from softennet.geometry.warp import sample_at, view_synthesis

H = W = 48


pytestmark = pytest.mark.usefixtures("float64")  # tests/conftest.py


def _render_plane(cam, model, n, d, T_w2c=None):
    """Analytic z-depth and texture of the plane ``n . X = d`` (world = target frame).

    ``T_w2c`` maps world points into this camera (identity for the target view). Returns
    depth (1, 1, H, W), image (1, 1, H, W), the world points (H*W, 3) and the valid mask.
    """
    T = torch.eye(4) if T_w2c is None else T_w2c
    R, t = T[:3, :3], T[:3, 3]
    n_c = R @ n
    d_c = d + n_c @ t
    rays, ok = C.unproject(C.pixel_grid(H, W)[None], cam[None], model)
    rays = rays[0]
    z = d_c / (rays @ n_c)
    pts_c = rays * z[:, None]
    pts_w = (pts_c - t) @ R  # R^T (X_c - t)
    tex = 0.5 + 0.25 * torch.sin(0.45 * pts_w[:, 0]) * torch.cos(0.35 * pts_w[:, 1]) + 0.1 * torch.sin(0.5 * pts_w[:, 2])
    ok = ok[0] & (z > 0) & (z < 20)  # the data's depth cap; grazing views beyond it are unsampled
    return z.reshape(1, 1, H, W), tex.reshape(1, 1, H, W), pts_w, ok.reshape(1, 1, H, W)


CAMS = {
    "pinhole": C.make_cam(W / 2, W / 2, (W - 1) / 2, (H - 1) / 2),
    "double_sphere": C.make_cam(22.0, 22.0, (W - 1) / 2 + 1.5, (H - 1) / 2 - 1.0, xi=0.5, alpha=0.6),
}


def test_identity_pose_returns_source():
    src = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(0))
    depth = 5 + torch.rand(2, 1, H, W)
    out = view_synthesis(src, depth, torch.eye(4).expand(2, 4, 4), CAMS["pinhole"], "pinhole")
    torch.testing.assert_close(out["coords"], C.pixel_grid(H, W).reshape(1, H, W, 2).expand(2, H, W, 2))
    torch.testing.assert_close(out["image"], src, atol=1e-10, rtol=0)
    torch.testing.assert_close(out["depth_in_source"], depth)
    assert out["mask"].shape == (2, 1, H, W) and out["mask"].min() == 1


def test_lateral_translation_closed_form():
    """Fronto-parallel plane at z = Z, camera shifted by tx: u_s = u - fx * tx / Z (pinhole)."""
    Z, tx = 8.0, 0.5
    cam = CAMS["pinhole"]
    T = torch.eye(4)
    T[0, 3] = -tx  # source camera sits at +tx in the target frame: P_s = P_t - (tx, 0, 0)
    src = torch.rand(1, 1, H, W, generator=torch.Generator().manual_seed(1))
    out = view_synthesis(src, torch.full((1, 1, H, W), Z), T[None], cam, "pinhole")
    grid = C.pixel_grid(H, W).reshape(H, W, 2)
    shift = cam[0] * tx / Z  # 1.5 px
    torch.testing.assert_close(out["coords"][0, ..., 0], grid[..., 0] - shift)
    torch.testing.assert_close(out["coords"][0, ..., 1], grid[..., 1])
    expected_mask = (grid[..., 0] - shift >= 0).to(torch.float64)
    torch.testing.assert_close(out["mask"][0, 0], expected_mask)
    # bilinear sampling at a 1.5 px shift: mean of the two neighbours, explicit loop reference
    for v in (0, 10, H - 1):
        for u in (2, 20, W - 1):
            ref = 0.5 * (src[0, 0, v, u - 2] + src[0, 0, v, u - 1])
            assert out["image"][0, 0, v, u].item() == pytest.approx(ref.item(), abs=1e-12)


@pytest.mark.parametrize("model", ["pinhole", "double_sphere"])
def test_plane_geometric_and_photometric(model):
    cam = CAMS[model]
    n = torch.tensor([0.2, -0.1, 1.0])
    n = n / n.norm()
    d = 6.0
    T_t2s = P.pose_vec_to_matrix(torch.tensor([[0.02, -0.05, 0.03]]), torch.tensor([[0.3, -0.2, 0.4]]))[0]
    depth_t, img_t, _, ok_t = _render_plane(cam, model, n, d)
    depth_s, img_s, _, ok_s = _render_plane(cam, model, n, d, T_t2s)
    depth_t = torch.where(ok_t, depth_t, torch.ones_like(depth_t))
    rays, _ = C.unproject(C.pixel_grid(H, W)[None], cam[None], model)
    out = view_synthesis(img_s, depth_t, T_t2s[None], cam, model)
    # where s's own depth is defined at all four bilinear neighbours
    mask = out["mask"].bool() & ok_t & (out["sample"](ok_s.double()) > 1 - 1e-9)
    # coverage: most of the frame stays in view after a small motion
    assert mask.double().mean() > 0.6
    # (1) geometric, exact: the carried depth equals the analytic depth of the source view's plane
    # at the projected coordinates (ray of the source camera through coords, intersected with the plane)
    R, t = T_t2s[:3, :3], T_t2s[:3, 3]
    n_s, d_s = R @ n, d + (R @ n) @ t
    rays_s, ok_r = C.unproject(out["coords"].reshape(1, -1, 2), cam[None], model)
    z_exact = (d_s / (rays_s[0] @ n_s)).reshape(1, 1, H, W)
    m = mask & ok_r.reshape(1, 1, H, W)
    torch.testing.assert_close(out["depth_in_source"][m], z_exact[m], rtol=1e-9, atol=1e-9)
    # (1b) geometric through the sampler (docs/method.md#the-embedded-phantom: well under 1%), away
    # from grazing rays where bilinear interpolation of a fast-varying depth is inexact
    near_axis = (rays.reshape(1, H, W, 3)[..., :2].norm(dim=-1) < 1.0).reshape(1, 1, H, W)
    sampled = out["sample"](torch.where(ok_s, depth_s, torch.zeros_like(depth_s)))
    rel = ((out["depth_in_source"] - sampled).abs() / sampled)[mask & near_axis]
    assert rel.numel() > 0.15 * H * W and rel.max() < 3e-3, rel.max()
    # the analytic carried depth: z-component of T_t2s applied to the plane point
    pts_s = P.transform_points(T_t2s[None], rays * depth_t.reshape(1, -1, 1))
    torch.testing.assert_close(out["depth_in_source"].reshape(1, -1), pts_s[..., 2])
    # (2) photometric: warped source reproduces the target texture, unwarped does not
    err_warp = (out["image"] - img_t).abs()[mask & near_axis].mean()
    err_none = (img_s - img_t).abs()[mask & near_axis].mean()
    assert err_warp < 2e-3 and err_warp < 0.1 * err_none, (err_warp, err_none)


def test_points_behind_source_camera_masked():
    cam = CAMS["pinhole"]
    T = torch.eye(4)
    T[2, 3] = -10.0  # source camera 10 cm ahead: points at z = 5 end up behind it
    out = view_synthesis(torch.rand(1, 1, H, W), torch.full((1, 1, H, W), 5.0), T[None], cam, "pinhole")
    assert out["mask"].sum() == 0
    assert torch.isfinite(out["image"]).all()


def test_gradients_flow_to_depth_and_pose():
    cam = CAMS["double_sphere"]
    depth = torch.full((1, 1, H, W), 6.0, requires_grad=True)
    aa = torch.tensor([[0.01, 0.02, 0.0]], requires_grad=True)
    tr = torch.tensor([[0.1, 0.0, 0.2]], requires_grad=True)
    src = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(2))
    out = view_synthesis(src, depth, P.pose_vec_to_matrix(aa, tr), cam, "double_sphere")
    (out["image"] * out["mask"]).mean().backward()
    for g in (depth.grad, aa.grad, tr.grad):
        assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_sample_at_align_corners_and_errors():
    x = torch.arange(12.0).reshape(1, 1, 3, 4)
    coords = torch.tensor([[[[0.0, 0.0], [3.0, 2.0], [1.5, 0.5]]]])
    out = sample_at(x, coords)
    assert out[0, 0, 0].tolist() == pytest.approx([0.0, 11.0, (1 + 2 + 5 + 6) / 4])
    with pytest.raises(ValueError, match="depth_t"):
        view_synthesis(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 4, 4), torch.eye(4)[None], CAMS["pinhole"])
    with pytest.raises(ValueError, match="T_t2s"):
        view_synthesis(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8), torch.eye(4), CAMS["pinhole"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cam = CAMS["double_sphere"].float()
    gen = torch.Generator().manual_seed(4)
    src = torch.rand(2, 3, H, W, generator=gen, dtype=torch.float32)
    depth = 4 + torch.rand(2, 1, H, W, generator=gen, dtype=torch.float32)
    T = P.pose_vec_to_matrix(torch.tensor([[0.01, 0.02, 0.0], [0.0, -0.03, 0.01]]),
                             torch.tensor([[0.2, 0.0, 0.1], [-0.1, 0.1, 0.3]])).float()
    ref = view_synthesis(src, depth, T, cam, "double_sphere")
    out = view_synthesis(src.cuda(), depth.cuda(), T.cuda(), cam, "double_sphere")  # cam left on the CPU
    for key in ("image", "mask", "coords", "depth_in_source"):
        torch.testing.assert_close(out[key].cpu(), ref[key], atol=1e-4, rtol=1e-4)
