"""Ring map PLY: round trip, voxel means, bounded memory, header count, errors; rings from geometry."""

import tracemalloc

import numpy as np
import pytest
from test_profile_synth import PipeSpec, axis_shift, make_pipe_run, wall_radius

from mapping.profile import ProfileBuilder, poses_at
from mapping.ring_map import PLY_DTYPE, RingMapError, RingMapWriter, read_ply
from pipeodo.core import lie


def test_round_trip_one_point_per_voxel(tmp_path):
    rng = np.random.default_rng(0)
    ijk = rng.choice(200**3, 500, replace=False)
    p = (np.stack(np.unravel_index(ijk, (200, 200, 200)), 1) + 0.5) * 0.01 - 1.0
    rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    dev = rng.normal(size=500) * 1e-3
    ch = rng.uniform(0, 10, 500)
    with RingMapWriter(tmp_path / "m.ply", voxel_m=0.01) as w:
        w.add(p, ch, rgb, dev)
    out = read_ply(tmp_path / "m.ply")
    assert out.dtype == PLY_DTYPE and out.shape == (500,)
    order = np.lexsort((out["z"], out["y"], out["x"]))
    ref = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
    assert np.allclose(np.stack([out["x"], out["y"], out["z"]], 1)[order], p[ref], atol=1e-6)
    assert (np.stack([out["red"], out["green"], out["blue"]], 1)[order] == rgb[ref]).all()
    assert np.allclose(out["deviation_mm"][order], dev[ref] * 1e3, atol=1e-4)
    assert np.allclose(out["chainage"][order], ch[ref], atol=1e-5)
    head = (tmp_path / "m.ply").read_bytes()[:400]
    assert b"format binary_little_endian 1.0" in head and b"element vertex 000000000500\n" in head


def test_points_in_one_voxel_are_averaged(tmp_path):
    p = np.array([[0.001, 0.001, 0.001], [0.003, 0.002, 0.004], [0.5, 0.5, 0.5]])
    rgb = np.array([[0, 10, 20], [100, 110, 120], [1, 2, 3]], dtype=np.uint8)
    with RingMapWriter(tmp_path / "a.ply", voxel_m=0.005) as w:
        w.add(p[:1], 1.0, rgb[:1], [0.001])
        w.add(p[1:], 1.0, rgb[1:], [0.003, 0.0])  # same voxel again, in a later ring
    out = np.sort(read_ply(tmp_path / "a.ply"), order="x")
    assert out.shape == (2,)
    assert np.allclose([out["x"][0], out["y"][0], out["z"][0]], [0.002, 0.0015, 0.0025], atol=1e-7)
    assert (out["red"][0], out["green"][0], out["blue"][0]) == (50, 60, 70)
    assert out["deviation_mm"][0] == pytest.approx(2.0)


def test_memory_is_bounded_and_points_are_not_kept(tmp_path):
    # 600 rings of 3000 points along 6 m of a 0.3 m pipe: 1.8 M points in, ~ 40 MB as float64 arrays
    phi = np.linspace(0, 2 * np.pi, 3000, endpoint=False)
    circle = np.stack([np.zeros_like(phi), 0.15 * np.cos(phi), 0.15 * np.sin(phi)], 1)
    tracemalloc.start()
    with RingMapWriter(tmp_path / "big.ply", voxel_m=0.005, flush_distance_m=0.3) as w:
        base = tracemalloc.get_traced_memory()[0]
        for k in range(600):
            x = 0.01 * k
            w.add(circle + [x, 0, 0], x, None, np.zeros(phi.size))
        peak = tracemalloc.get_traced_memory()[1] - base
        active = w.peak_active
    tracemalloc.stop()
    n_in = 600 * 3000
    assert w.points_in == n_in
    assert active < 32 * 260  # a circle crosses ~4/pi x 188 voxels; 0.3 m / 0.01 m + 1 ring slices
    assert peak < 8e6  # far below the 43 MB the points would take
    out = read_ply(tmp_path / "big.ply")
    assert out.shape[0] == w.count
    per_ring = np.unique(np.floor(circle[:, 1:] / 0.005), axis=0).shape[0]  # each ring has its own x slice
    assert out.shape[0] == 600 * per_ring
    r = np.hypot(out["y"], out["z"])
    assert np.abs(r - 0.15).max() < 0.004


def test_ring_map_of_a_synthetic_pipe_is_on_the_true_wall(tmp_path):
    spec = PipeSpec(start_m=101.0, end_m=104.0, stop_at_m=None, bump_at_m=102.6, radial_noise_m=0.0, centre_noise_m=0.0)
    run = make_pipe_run(spec)
    t = np.array([r.t_ns for r in run.rings]) * 1e-9
    R, p = poses_at(run.traj, t)
    T = lie.se3_from_Rp(R, p)
    b = ProfileBuilder(spec.diameter_m)
    with RingMapWriter(tmp_path / "pipe.ply", voxel_m=0.004) as w:
        for k, ring in enumerate(run.rings):
            rp = b.add(ring, T[k], spec.start_m + spec.speed_m_s * (t[k] - 1.0))
            w.add(
                rp.points_W, run.ring_chainage_m[k], np.full((rp.points_W.shape[0], 3), 128, np.uint8), rp.deviation_m
            )
    out = read_ply(tmp_path / "pipe.ply")
    # distance of each map point from the true wall: radius about the (shifted) axis vs wall radius
    ch = out["chainage"].astype(float)
    c, _, up, right = run.centreline.frame(ch)
    v = np.stack([out["x"], out["y"], out["z"]], 1) - c - axis_shift(spec, ch, up, right)
    x_up, x_right = np.sum(v * up, 1), np.sum(v * right, 1)
    rad = np.hypot(x_up, x_right)
    ang = np.mod(np.arctan2(x_right, x_up), 2 * np.pi)
    err = rad - wall_radius(spec, out["chainage"].astype(float), ang)
    assert np.mean(np.abs(err)) < 5e-4
    assert np.allclose(out["deviation_mm"], (rad - spec.diameter_m / 2) * 1e3, atol=0.6)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(RingMapError, match=r"points_W must be \(N, 3\)"):
        RingMapWriter(tmp_path / "e.ply").add(np.zeros((3, 2)), 0.0)
    (tmp_path / "x.ply").write_bytes(b"hello\n")
    with pytest.raises(RingMapError, match="x.ply: not a PLY file"):
        read_ply(tmp_path / "x.ply")
    with RingMapWriter(tmp_path / "t.ply") as w:
        w.add(np.array([[0.0, 0, 0], [1.0, 1, 1]]), 0.0)
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t2.ply").write_bytes(data[:-5])
    with pytest.raises(RingMapError, match="t2.ply: truncated: header says 2 vertices"):
        read_ply(tmp_path / "t2.ply")
    with pytest.raises(RingMapError, match="more than"):
        RingMapWriter(tmp_path / "far.ply").add(np.array([[1e5, 0.0, 0.0]]), 0.0)
