"""Collision-aware preprocessing: analytic silhouettes, thin poles, flat walls, invalid pixels, batching, CLI."""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import make_scene

from cmrl_ti.config import CAMERA_PROFILES, CollisionAwareConfig

# 63 x 63: an odd size puts the centre pixel's ray exactly on the optical axis and row 31 in the level plane.
ODD = dataclasses.replace(CAMERA_PROFILES["cpu"], width_px=63, height_px=63, sampling="point")
CA = CollisionAwareConfig()
R_INFL = CA.d_uav_m / 2.0
LOOK_Y = (0.0, 0.0, math.pi / 2)  # level, looking along +y
ROW = 31  # the central row: level rays


def render(camera, scene, poses):
    """Depth of ``scene`` from each pose ``(x, y, z, roll, pitch, yaw)``. Shape: (N, H, W)."""
    from cmrl_ti.sim.render import DepthRenderer
    from cmrl_ti.sim.scene_batch import pack_scenes

    poses = np.asarray(poses, np.float32).reshape(-1, 6)
    r = DepthRenderer(camera, len(poses))
    return r.render(torch.from_numpy(poses[:, :3].copy()), torch.from_numpy(poses[:, 3:].copy()),
                    pack_scenes([scene]), torch.zeros(len(poses), dtype=torch.int32)).clone()


def ca(depth, camera=ODD, cfg=CA):
    from cmrl_ti.represent.collision_aware import collision_aware

    return collision_aware(depth, camera, cfg)


def expected_columns(camera, radius_m, dist_m):
    """Columns whose level centre ray passes within ``radius_m`` of a vertical axis ``dist_m`` straight ahead."""
    half = math.asin(radius_m / dist_m)  # tangent angle of the silhouette
    f, cx = camera.focal_px, camera.width_px / 2.0
    cols = [j for j in range(camera.width_px) if abs(math.atan((cx - (j + 0.5)) / f)) < half]
    return min(cols), max(cols)


def near_columns(row, threshold_m):
    cols = torch.nonzero(row < threshold_m).flatten()
    return int(cols.min()), int(cols.max())


def test_cylinder_silhouette_grows_by_the_projected_inflation(rt):
    r, dist = 0.3, 4.0
    raw = render(ODD, make_scene([[0.0, 5.0 + dist, r]]), [(0.0, 5.0, 3.0, *LOOK_Y)])[0]
    out = ca(raw)
    valid = raw > 0
    assert torch.all(out[valid] <= raw[valid] - R_INFL + 1e-6)  # never deeper than I_corr
    # Background of the central row is beyond the range (far wall 33 m away): "near" is well below it.
    assert raw[ROW, 0].item() == ODD.max_range_m
    assert near_columns(raw[ROW], 9.0) == expected_columns(ODD, r, dist)
    lo, hi = near_columns(out[ROW], 9.0)
    exp_lo, exp_hi = expected_columns(ODD, r + R_INFL, dist)
    assert abs(lo - exp_lo) <= 1 and abs(hi - exp_hi) <= 1
    raw_lo, raw_hi = expected_columns(ODD, r, dist)
    assert lo < raw_lo and hi > raw_hi  # grows on both sides (1.7 px at 4 m: points sit on pixel centres)
    # The spilled pixels read roughly the obstacle's distance, not the background's.
    assert out[ROW, lo].item() == pytest.approx(dist - r, abs=0.3)


def test_thin_pole_grows_to_the_uav_size(rt):
    cam = dataclasses.replace(ODD, sampling="footprint")  # point sampling can miss a 2 cm pole entirely
    r, dist = 0.01, 2.0
    raw = render(cam, make_scene([[0.0, 5.0 + dist, r]]), [(0.0, 5.0, 3.0, *LOOK_Y)])[0]
    raw_lo, raw_hi = near_columns(raw[ROW], 9.0)
    assert 1 <= raw_hi - raw_lo + 1 <= 2
    lo, hi = near_columns(ca(raw, cam)[ROW], 9.0)
    exp_lo, exp_hi = expected_columns(cam, r + R_INFL, dist)  # 2 * f * 0.16 / 2 m = about 7 px
    assert exp_hi - exp_lo + 1 >= 6
    assert abs((hi - lo) - (exp_hi - exp_lo)) <= 2
    assert lo <= raw_lo - 2 and hi >= raw_hi + 2


def test_flat_wall_is_raw_minus_half_the_uav(rt):
    # Facing the x = +10 wall from 4 m, level: the wall fills the view (no floor, ceiling or side wall).
    raw = render(ODD, make_scene([]), [(6.0, 10.0, 3.0, 0.0, 0.0, 0.0)])[0]
    assert torch.allclose(raw, torch.full_like(raw, 4.0), atol=1e-5)
    assert torch.equal(ca(raw), raw - R_INFL)


def test_smooth_floor_edges_are_not_discontinuities(rt):
    from cmrl_ti.represent.collision_aware import edge_points

    # Ceiling, out-of-range band, floor: Canny fires where the floor reaches the range limit, the jump test
    # rejects it (about 7 % per row there), so nothing is inflated.
    raw = render(ODD, make_scene([]), [(0.0, 5.0, 3.0, *LOOK_Y)])[0]
    points = edge_points(raw, ODD, CA)
    assert points.canny.any() and not points.discontinuity.any() and points.points_c.shape == (0, 3)
    assert torch.equal(ca(raw), raw - R_INFL)
    # With no jump threshold the same edges are inflated: the test above is the threshold's doing.
    assert edge_points(raw, ODD, dataclasses.replace(CA, min_jump_ratio=0.0)).discontinuity.any()


def test_invalid_pixels_stay_invalid_unless_covered(rt):
    from cmrl_ti.represent.collision_aware import edge_points

    wall = render(ODD, make_scene([]), [(6.0, 10.0, 3.0, 0.0, 0.0, 0.0)])[0]
    raw = wall.clone()
    raw[10:20, 20:30] = 0.0  # a hole (10 x 10)
    isolated = [(40, 5), (45, 50), (50, 30), (55, 10), (35, 45)]
    for k, (i, j) in enumerate(isolated):
        raw[i, j] = (0.0, float("nan"), -1.0, float("nan"), 0.0)[k]
    invalid = ~(raw > 0)
    points = edge_points(raw, ODD, CA)
    assert not points.snapped[0][invalid].any()  # points only on valid pixels
    far_from_hole = torch.ones_like(invalid)
    far_from_hole[7:23, 17:33] = False
    assert not points.canny[0][far_from_hole].any()  # isolated dropouts read as the wall: no edge at all
    out = ca(raw)
    assert torch.isfinite(out).all()
    assert torch.allclose(out[~invalid], raw[~invalid] - R_INFL, atol=1e-5)
    for i, j in isolated:
        assert out[i, j].item() == 0.0
    hole = out[10:20, 20:30]
    assert torch.all(hole[3:7, 3:7] == 0.0)  # the centre is beyond every sphere's reach
    covered = hole[hole > 0]
    assert covered.numel() > 0 and torch.all(covered >= 4.0 - R_INFL - 1e-5)  # the rim takes I_infl


def test_invalid_background_acts_like_far_background(rt):
    r, dist = 0.3, 4.0
    raw = render(ODD, make_scene([[0.0, 5.0 + dist, r]]), [(0.0, 5.0, 3.0, *LOOK_Y)])[0]
    holed = torch.where(raw >= ODD.max_range_m, 0.0, raw)  # out of range reported as invalid, as cameras do
    out, out_holed = ca(raw), ca(holed)
    valid = holed > 0
    assert torch.allclose(out_holed[valid], out[valid], atol=1e-6)
    spill = ~valid & (out < 9.0)
    assert spill.any() and torch.allclose(out_holed[spill], out[spill], atol=1e-6)
    assert torch.all(out_holed[~valid & ~spill] == 0.0)


def test_values_beyond_the_range_are_far_not_invalid(rt):
    raw = render(ODD, make_scene([[0.0, 9.0, 0.3]]), [(0.0, 5.0, 3.0, *LOOK_Y)])[0]
    beyond = raw.clone()
    far = raw >= ODD.max_range_m
    beyond[far] = torch.where(torch.rand(int(far.sum()), generator=torch.Generator().manual_seed(0)) < 0.5,
                              float("inf"), 1.0e6)
    assert torch.equal(ca(beyond), ca(raw))
    assert torch.all(ca(raw)[far] > 0.0)


def _brute_force_ca(raw, points, camera, cfg):
    """Every pixel's ray against every sphere (numpy), fused as the module docstring says."""
    raw = raw.numpy().astype(np.float64)
    f, h, w = camera.focal_px, camera.height_px, camera.width_px
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([np.ones((h, w)), (w / 2 - (jj + 0.5)) / f, (h / 2 - (ii + 0.5)) / f], -1).reshape(-1, 1, 3)
    c = points.numpy().astype(np.float64)[None]  # (1, P, 3)
    r = cfg.d_uav_m / 2
    dd, b, c2 = (d * d).sum(-1), (d * c).sum(-1), (c * c).sum(-1) - r * r
    disc = b * b - dd * c2
    s = np.where((disc >= 0) & (b > 0), (b - np.sqrt(np.maximum(disc, 0))) / dd, np.inf)
    s = np.where(c2 <= 0, 0.0, s)
    infl = s.min(1).reshape(h, w) if c.shape[1] else np.full((h, w), np.inf)
    valid = raw > 0
    corr = np.where(valid, np.minimum(raw, camera.max_range_m) - r, np.inf)
    fused = np.minimum(infl, corr)
    return np.where(np.isinf(fused), 0.0, np.clip(fused, 0.0, camera.max_range_m))


def test_inflation_equals_brute_force_ray_casting(rt):
    from cmrl_ti.represent.collision_aware import edge_points

    # Near obstacles (large projected spheres, one reaching past the image border) and far thin ones.
    scene = make_scene([[0.0, 5.9, 0.2], [1.2, 8.0, 0.05], [-1.5, 9.0, 0.4], [0.3, 12.0, 0.02]])
    raw = render(ODD, scene, [(0.0, 5.0, 3.0, 0.0, 0.1, math.pi / 2)])[0]
    raw[50:54, 5:9] = float("nan")
    points = edge_points(raw, ODD, CA)
    assert points.points_c.shape[0] > 50 and points.points_c[:, 0].min() < 0.9
    ref = _brute_force_ca(raw, points.points_c, ODD, CA)
    # float32 vs float64: grazing rays amplify rounding to ~0.2 mm; a pixel a box missed would be off by metres.
    np.testing.assert_allclose(ca(raw).numpy(), ref, atol=1e-3)


def test_camera_inside_a_sphere_reads_zero_everywhere(rt):
    # A pole surface 0.1 m ahead is within d_uav / 2: the UAV already touches it.
    raw = render(ODD, make_scene([[0.0, 5.12, 0.02]]), [(0.0, 5.0, 3.0, *LOOK_Y)])[0]
    assert raw[ROW].min().item() == pytest.approx(0.1, abs=1e-3)
    assert torch.all(ca(raw) == 0.0)


def test_batch_equals_one_image_at_a_time_and_reuse(rt):
    from cmrl_ti.represent.collision_aware import CollisionAwareProcessor

    rng = np.random.default_rng(3)
    cyl = np.column_stack([rng.uniform(-8, 8, 40), rng.uniform(4, 30, 40), rng.uniform(0.01, 0.5, 40)])
    poses = [(rng.uniform(-6, 6), rng.uniform(0.5, 3), rng.uniform(1, 5), 0.0, rng.uniform(-0.3, 0.3),
              math.pi / 2 + rng.uniform(-0.6, 0.6)) for _ in range(6)]
    cam = CAMERA_PROFILES["cpu"]
    depth = render(cam, make_scene(cyl), poses)
    depth[2, 10:14, 30:40] = 0.0
    depth[4, 40, 3] = float("nan")
    proc = CollisionAwareProcessor(cam, CA)
    batch = proc(depth)
    assert batch.shape == depth.shape and batch.dtype == torch.float32
    assert (batch < (depth - R_INFL).clamp(min=0) - 1e-3).any()  # something was inflated
    singles = torch.stack([proc(img) for img in depth])
    assert torch.equal(batch, singles)
    assert torch.equal(proc(depth), batch)  # buffers reused, nothing leaks between calls
    assert torch.equal(proc(depth.double()), batch)  # float64 accepted


@pytest.mark.parametrize("bad,message", [
    (torch.zeros(64, 64), "(63, 63)"),
    (torch.zeros(2, 1, 63, 63), "(H, W) or (N, H, W)"),
    (torch.zeros(0, 63, 63), "empty batch"),
    (torch.zeros(63, 63, dtype=torch.int32), "float32 or float64"),
    (np.zeros((63, 63), np.float32), "torch.Tensor"),
])
def test_bad_input_raises_a_clear_error(rt, bad, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ca(bad)


def test_processor_must_use_the_runtime_device(rt):
    from cmrl_ti.represent.collision_aware import CollisionAwareProcessor

    with pytest.raises(ValueError, match="does not match the runtime"):
        CollisionAwareProcessor(ODD, CA, device="cuda")


def _cli(argv):
    from cmrl_ti.cli import cmd_ca

    parser = argparse.ArgumentParser(prog="cmrl")
    cmd_ca.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_writes_npy_and_png_and_rejects_wrong_resolution(rt, tmp_path, capsys):
    from cmrl_ti.cli.common import CommandError

    cam = CAMERA_PROFILES["cpu"]
    depth = render(cam, make_scene([[0.0, 8.0, 0.3], [1.0, 7.0, 0.02]]),
                   [(0.0, 5.0, 3.0, *LOOK_Y), (0.5, 4.0, 2.0, 0.0, 0.2, 1.4)]).numpy()
    src, out, png = tmp_path / "depth.npy", tmp_path / "ca.npy", tmp_path / "grid.png"
    np.save(src, depth)
    assert _cli(["ca", "--in", str(src), "--out", str(out), "--png", str(png)]) == 0
    assert "2 image(s) 64x64" in capsys.readouterr().out
    written = np.load(out)
    assert written.shape == depth.shape and written.dtype == np.float32
    np.testing.assert_array_equal(written, ca(torch.from_numpy(depth), cam).numpy())
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.save(src, depth[0])  # one (H, W) image
    assert _cli(["ca", "--in", str(src), "--out", str(out)]) == 0
    assert np.load(out).shape == (64, 64)
    np.save(src, depth[:, :48, :48])
    with pytest.raises(CommandError, match=r"48x48 .* 'cpu' is 64x64"):
        _cli(["ca", "--in", str(src), "--out", str(tmp_path / "no.npy")])
    assert not (tmp_path / "no.npy").exists()
    assert _cli(["ca", "--in", str(src), "--out", str(out), "--set", "camera.width_px=48",
                 "--set", "camera.height_px=48"]) == 0
