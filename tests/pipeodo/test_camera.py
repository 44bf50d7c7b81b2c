"""Equidistant fisheye model: agreement with OpenCV and project/unproject round trips."""

import cv2
import numpy as np

from pipeodo.core.camera import FisheyeCamera


def _cam():
    return FisheyeCamera(640, 480, 190.0, 188.0, 321.0, 238.5, (0.02, -0.01, 0.003, -0.0005))


def test_project_matches_opencv_fisheye():
    cam = _cam()
    rng = np.random.default_rng(1)
    p = rng.uniform([-1, -1, 0.2], [1, 1, 2], size=(500, 3))
    uv, _ = cam.project(p)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.array(cam.k))
    assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-6


def test_unproject_round_trip_every_pixel():
    cam = _cam()
    rays = cam.pixel_rays()
    has_ray = np.isfinite(rays[..., 0])
    assert np.allclose(np.linalg.norm(rays[has_ray], axis=-1), 1.0)
    uv, _ = cam.project(rays * 2.5)
    v, u = np.mgrid[0:480, 0:640]
    # inside the field of view (theta < 90 deg) the distortion polynomial is invertible
    inside = has_ray & (rays[..., 2] > 0.0)
    assert inside.mean() > 0.8
    assert np.abs(uv[..., 0] - u)[inside].max() < 1e-6 and np.abs(uv[..., 1] - v)[inside].max() < 1e-6


def test_points_behind_are_invalid():
    _, ok = _cam().project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert not ok[0] and ok[1]


def test_corners_beyond_invertible_distortion_have_no_ray():
    cam = _cam()
    rays = cam.unproject(np.array([[0.0, 0.0], [cam.cx, cam.cy]]))
    assert np.all(np.isnan(rays[0])) and np.allclose(rays[1], [0, 0, 1])


def test_scaled_camera_maps_pixel_centres_of_the_decimated_image():
    import numpy as np

    from pipeodo.core.camera import FisheyeCamera

    cam = FisheyeCamera(640, 480, 300.0, 301.0, 319.5, 239.5, (0.01, -0.002, 0.0, 0.0))
    half = cam.scaled(0.5)
    assert (half.width, half.height, half.k) == (320, 240, cam.k)
    p_C = np.array([[0.1, -0.05, 1.0], [0.3, 0.2, 0.8]])
    uv, ok = cam.project(p_C)
    uv2, ok2 = half.project(p_C)
    assert ok.all() and ok2.all()
    np.testing.assert_allclose(uv2, (uv + 0.5) * 0.5 - 0.5, atol=1e-12)
