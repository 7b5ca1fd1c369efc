"""Cameras and poses: round trips, valid domains, closed forms, kornia agreement."""
import math

import numpy as np
import pytest
import torch

from softennet.geometry import cameras as C
from softennet.geometry import pose as P



pytestmark = pytest.mark.usefixtures("float64")  # tests/conftest.py


def _ds_project_loop(p, cam):
    """Reference: the double-sphere projection of docs/method.md#double-sphere, one point at a time in plain Python."""
    fx, fy, cx, cy, xi, alpha = [float(v) for v in cam]
    x, y, z = [float(v) for v in p]
    d1 = math.sqrt(x * x + y * y + z * z)
    k = xi * d1 + z
    d2 = math.sqrt(x * x + y * y + k * k)
    den = alpha * d2 + (1 - alpha) * k
    w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    w2 = (w1 + xi) / math.sqrt(2 * w1 * xi + xi * xi + 1)
    return fx * x / den + cx, fy * y / den + cy, (z > -w2 * d1) and z > 0


def _random_points(n, gen, max_angle_deg):
    """Points within ``max_angle_deg`` of the optical axis, 1..20 cm away."""
    theta = torch.rand(n, generator=gen) * math.radians(max_angle_deg)
    phi = torch.rand(n, generator=gen) * 2 * math.pi
    r = 1 + 19 * torch.rand(n, generator=gen)
    d = torch.stack([torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)], -1)
    return (d * r[:, None])[None]


@pytest.mark.parametrize("model,cam,max_angle", [
    ("pinhole", C.make_cam(32.0, 30.0, 31.5, 29.0), 60),
    ("double_sphere", C.make_cam(20.0, 21.0, 31.5, 31.5, xi=0.4, alpha=0.55), 85),
    ("double_sphere", C.make_cam(25.0, 25.0, 30.0, 33.0, xi=-0.2, alpha=0.3), 70),
])
def test_project_unproject_round_trip(model, cam, max_angle):
    gen = torch.Generator().manual_seed(0)
    pts = _random_points(500, gen, max_angle)
    cam = cam[None].to(torch.float64)
    uv, valid = C.project(pts, cam, model)
    assert valid.all()
    rays, rvalid = C.unproject(uv, cam, model)
    assert rvalid.all()
    torch.testing.assert_close(rays[..., 2], torch.ones_like(rays[..., 2]))
    back = rays * pts[..., 2:3]  # z-depth convention
    torch.testing.assert_close(back, pts, atol=1e-9, rtol=1e-9)
    # the other way round: pixels -> rays -> pixels
    grid = C.pixel_grid(8, 8, dtype=torch.float64)[None] * 8
    rays, rvalid = C.unproject(grid, cam, model)
    uv2, pvalid = C.project(rays * 3.0, cam, model)
    assert (rvalid & pvalid).any()
    torch.testing.assert_close(uv2[rvalid], grid[rvalid], atol=1e-9, rtol=0)


def test_double_sphere_matches_reference_loop():
    gen = torch.Generator().manual_seed(1)
    cam = C.make_cam(20.0, 22.0, 31.0, 32.0, xi=0.6, alpha=0.7, dtype=torch.float64)
    pts = torch.randn(1, 200, 3, generator=gen) * 5
    uv, valid = C.project(pts, cam[None], "double_sphere")
    for i in range(200):
        u, v, ok = _ds_project_loop(pts[0, i], cam)
        assert bool(valid[0, i]) == ok
        if ok:
            assert uv[0, i, 0].item() == pytest.approx(u, abs=1e-9)
            assert uv[0, i, 1].item() == pytest.approx(v, abs=1e-9)


def test_double_sphere_zero_params_is_pinhole():
    gen = torch.Generator().manual_seed(2)
    cam = C.make_cam(30.0, 28.0, 31.5, 30.5, dtype=torch.float64)[None]
    pts = _random_points(300, gen, 70)
    pts = torch.cat([pts, torch.tensor([[[1.0, 2.0, -3.0], [0.5, 0.5, 0.0]]])], dim=1)
    uv_p, ok_p = C.project(pts, cam, "pinhole")
    uv_d, ok_d = C.project(pts, cam, "double_sphere")
    assert torch.equal(ok_p, ok_d)
    assert not ok_p[0, -2:].any()  # behind / on the camera plane: no z-depth
    torch.testing.assert_close(uv_d[ok_d], uv_p[ok_p], atol=1e-10, rtol=0)
    grid = C.pixel_grid(16, 16, dtype=torch.float64)[None] * 4
    r_p, v_p = C.unproject(grid, cam, "pinhole")
    r_d, v_d = C.unproject(grid, cam, "double_sphere")
    assert v_p.all() and v_d.all()
    torch.testing.assert_close(r_d, r_p, atol=1e-10, rtol=0)


def test_pinhole_closed_form():
    cam = C.make_cam(10.0, 20.0, 5.0, 6.0, dtype=torch.float64)[None]
    uv, valid = C.project(torch.tensor([[[2.0, -1.0, 4.0]]]), cam, "pinhole")
    assert valid.item()
    torch.testing.assert_close(uv[0, 0], torch.tensor([10 * 2 / 4 + 5, 20 * -1 / 4 + 6]))


def test_double_sphere_invalid_domains_flagged():
    # alpha > 0.5: unprojection is only defined for r2 < 1 / (2 alpha - 1)
    fx = 10.0
    cam = C.make_cam(fx, fx, 0.0, 0.0, xi=0.3, alpha=0.8, dtype=torch.float64)[None]
    r_lim = math.sqrt(1 / (2 * 0.8 - 1))
    uv = torch.tensor([[[0.5 * r_lim * fx, 0.0], [1.01 * r_lim * fx, 0.0], [3 * r_lim * fx, 0.0]]])
    rays, valid = C.unproject(uv, cam, "double_sphere")
    assert valid[0, 0] and not valid[0, 1] and not valid[0, 2]
    assert torch.isfinite(rays).all()
    # projection: points behind the camera (z <= 0) are invalid for z-depth, even where the
    # double sphere itself could project them (wide field of view)
    cam2 = C.make_cam(10.0, 10.0, 0.0, 0.0, xi=0.9, alpha=0.6, dtype=torch.float64)[None]
    pts = torch.tensor([[[1.0, 0.0, -0.05], [1.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    uv, valid = C.project(pts, cam2, "double_sphere")
    assert valid.tolist() == [[False, True, False]]
    assert torch.isfinite(uv).all()


def test_gradients_finite_with_invalid_points():
    cam = C.make_cam(20.0, 20.0, 16.0, 16.0, xi=0.5, alpha=0.7)[None].requires_grad_(True)
    pts = torch.tensor([[[1.0, 2.0, 5.0], [0.0, 0.0, -1.0], [3.0, 0.0, 0.0]]], requires_grad=True)
    uv, valid = C.project(pts, cam, "double_sphere")
    (uv * valid[..., None]).sum().backward()
    assert torch.isfinite(pts.grad).all() and torch.isfinite(cam.grad).all()
    assert pts.grad[0, 0].abs().sum() > 0
    uvq = torch.tensor([[[16.0, 16.0], [1000.0, 16.0]]], requires_grad=True)
    rays, rvalid = C.unproject(uvq, cam, "double_sphere")
    assert rvalid.tolist() == [[True, False]]
    rays.sum().backward()
    assert torch.isfinite(uvq.grad).all()


def test_pixel_grid_and_scale_cam():
    g = C.pixel_grid(2, 3)
    assert g.tolist() == [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1]]
    cam = C.make_cam(100.0, 100.0, 99.5, 49.5, xi=0.3, alpha=0.6, dtype=torch.float64)
    s = C.scale_cam(cam, 0.5, 0.25)
    # centred principal point of a 200x100 image stays centred at 100x25
    assert s.tolist() == pytest.approx([50.0, 25.0, 49.5, 12.0, 0.3, 0.6])
    # a 3D point lands on the same physical spot: u1 = (u0 + 0.5) sx - 0.5
    pt = torch.tensor([[[1.0, -2.0, 7.0]]])
    uv0, _ = C.project(pt, cam[None], "double_sphere")
    uv1, _ = C.project(pt, s[None], "double_sphere")
    torch.testing.assert_close(uv1[0, 0], (uv0[0, 0] + 0.5) * torch.tensor([0.5, 0.25]) - 0.5)
    batched = C.scale_cam(torch.stack([cam, cam]), 2.0, 2.0)
    assert batched.shape == (2, 6)


def test_cam_from_K_and_errors():
    K = np.array([[227.60416, 0, 237.5], [0, 227.60416, 237.5], [0, 0, 1]])
    cam = C.cam_from_K(K)
    assert cam.tolist() == pytest.approx([227.60416, 227.60416, 237.5, 237.5, 0, 0])
    torch.testing.assert_close(C.cam_to_K(cam), torch.as_tensor(K))
    with pytest.raises(ValueError, match="model"):
        C.project(torch.zeros(1, 1, 3), cam[None], "fisheye")
    with pytest.raises(ValueError, match=r"\(B, 6\)"):
        C.project(torch.zeros(1, 1, 3), cam[None, :4], "pinhole")
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        C.project(torch.zeros(1, 3), cam[None], "pinhole")
    assert C.fov_focal(64, 90.0) == pytest.approx(32.0)


# ----------------------------------------------------------------------------------- poses


def _rodrigues(aa):
    theta = float(np.linalg.norm(aa))
    k = aa / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx


def test_axis_angle_and_pose_vec_against_rodrigues():
    aa = torch.tensor([[0.3, -0.2, 0.5], [0.0, 0.0, 1.2]])
    t = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.0, 0.5]])
    T = P.pose_vec_to_matrix(aa, t)
    assert T.shape == (2, 4, 4)
    for i in range(2):
        np.testing.assert_allclose(T[i, :3, :3].numpy(), _rodrigues(aa[i].numpy()), atol=1e-6)
        np.testing.assert_allclose(T[i, :3, 3].numpy(), t[i].numpy())
        np.testing.assert_allclose(T[i, 3].numpy(), [0, 0, 0, 1])


def test_quaternion_xyzw_order():
    # 90 degrees about z: (x, y, z, w) = (0, 0, sin45, cos45)
    s = math.sqrt(0.5)
    R = P.quaternion_to_matrix(torch.tensor([[0.0, 0.0, s, s]]))
    np.testing.assert_allclose(R[0].numpy(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    # general case against the axis-angle form: q = (k sin(th/2), cos(th/2))
    aa = np.array([0.2, -0.4, 0.7])
    th = np.linalg.norm(aa)
    q = np.concatenate([aa / th * math.sin(th / 2), [math.cos(th / 2)]])
    np.testing.assert_allclose(P.quaternion_to_matrix(torch.tensor(q)[None])[0].numpy(), _rodrigues(aa), atol=1e-9)


def test_invert_pose_and_unity_flip():
    gen = torch.Generator().manual_seed(3)
    T = P.pose_vec_to_matrix(torch.randn(4, 3, generator=gen), torch.randn(4, 3, generator=gen))
    torch.testing.assert_close(P.invert_pose(T), torch.linalg.inv(T))
    F = torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0]))
    torch.testing.assert_close(P.unity_to_right_handed(T), F @ T @ F)
    torch.testing.assert_close(P.unity_to_right_handed(P.unity_to_right_handed(T)), T)
    # a left-handed rotation (det +1 in its own frame) stays a proper rotation
    assert torch.allclose(torch.det(P.unity_to_right_handed(T)[:, :3, :3]), torch.ones(4))
    pts = torch.randn(4, 5, 3, generator=gen)
    homo = torch.cat([pts, torch.ones(4, 5, 1)], -1)
    torch.testing.assert_close(P.transform_points(T, pts), (homo @ T.transpose(1, 2))[..., :3])
