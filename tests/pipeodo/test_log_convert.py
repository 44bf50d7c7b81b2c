"""pipeodo.core.types <-> ROS conversions: PointCloud2 layouts, CAN, GPS label, timing stats."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeodo.core import types as pt
from pipeodo.core.errors import LogError
from pipeodo.services.io import convert
from pipeodo.services.io.ros_types import typestore
from pipeodo.services.io.stats import timing


def _cloud(
    pts: np.ndarray, *, step: int, offsets: tuple[int, int, int], bigendian: bool, f64: bool, height: int, pad: int
):
    T = typestore().types
    PF = T["sensor_msgs/msg/PointField"]
    n = len(pts)
    width = n // height
    bo = ">" if bigendian else "<"
    dt = np.dtype(
        {
            "names": ["x", "y", "z"],
            "formats": [bo + ("f8" if f64 else "f4")] * 3,
            "offsets": list(offsets),
            "itemsize": step,
        }
    )
    rec = np.zeros(n, dtype=dt)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rows = rec.view(np.uint8).reshape(height, width * step)
    row_step = width * step + pad
    data = np.zeros((height, row_step), dtype=np.uint8)
    data[:, : width * step] = rows
    fields = [PF(name=nm, offset=o, datatype=8 if f64 else 7, count=1) for nm, o in zip("xyz", offsets)]
    fields.append(PF(name="intensity", offset=step - 1, datatype=2, count=1))
    H = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="lidar")
    return T["sensor_msgs/msg/PointCloud2"](H, height, width, fields, bigendian, step, row_step, data.ravel(), True)


@settings(max_examples=40, deadline=None)
@given(
    n_rows=st.integers(1, 4),
    width=st.integers(0, 30),
    f64=st.booleans(),
    bigendian=st.booleans(),
    extra=st.integers(0, 9),
    order=st.permutations([0, 1, 2]),
    pad=st.integers(0, 7),
)
def test_pointcloud2_any_layout(n_rows, width, f64, bigendian, extra, order, pad):
    size = 8 if f64 else 4
    offsets = tuple(size * k for k in order)
    step = 3 * size + extra + 1  # room for a trailing uint8 field
    pts = np.random.default_rng(width).normal(size=(n_rows * width, 3)).astype(np.float32)
    msg = _cloud(pts, step=step, offsets=offsets, bigendian=bigendian, f64=f64, height=n_rows, pad=pad)
    out = convert.pointcloud_from_ros(msg)
    assert out.t_ns == 1_000_000_002 and out.points_L.dtype == np.float32
    np.testing.assert_array_equal(out.points_L, pts)


def test_pointcloud2_bad_fields():
    T = typestore().types
    msg = convert.pointcloud_to_ros(pt.PointCloud(0, np.zeros((3, 3), np.float32)))
    msg.fields = msg.fields[:2]
    with pytest.raises(LogError, match=r"/lidar/points: PointCloud2 lacks field\(s\) z \(has x, y\); expected x, y, z"):
        convert.pointcloud_from_ros(msg, "/lidar/points")
    msg = convert.pointcloud_to_ros(pt.PointCloud(0, np.zeros((3, 3), np.float32)))
    msg.data = msg.data[:20]
    with pytest.raises(LogError, match="PointCloud2 data has 20 bytes, too few for 1x3 points of 12 bytes"):
        convert.pointcloud_from_ros(msg, "/lidar/points")
    assert T  # typestore reachable


def test_can_frame_and_gps_label_round_trip():
    f = pt.CanFrame(7, 0x1ABCDEF0, b"\x01\x02\x03", is_extended=True)
    back = convert.can_from_ros(convert.can_to_ros(f))
    assert back == f and back.dlc == 3
    with pytest.raises(LogError, match="9 data bytes, expected at most 8"):
        convert.can_to_ros(pt.CanFrame(7, 0x10, bytes(9)))
    g = pt.GpsFix(5, 1.0, 2.0, 3.0, np.eye(3), "marker-3")
    assert convert.gps_from_ros(convert.gps_to_ros(g)).label == "marker-3"


def test_timing_from_geometry():
    t = np.arange(0, 1000) * 10_000_000  # 100 Hz
    t = np.delete(t, np.r_[100:105, 500:502])  # 60 ms and 30 ms holes
    tm = timing(t)
    assert tm.count == 993 and tm.rate_hz == pytest.approx(992 / 9.99)
    assert tm.max_gap_s == pytest.approx(0.06) and tm.n_gaps == 1  # 30 ms = 3 periods is not > 3x
    hdr = t.copy()
    hdr[10], hdr[20] = hdr[10] - 25_000_000, hdr[20] - 12_000_000
    tm = timing(t, hdr)
    assert tm.n_backwards == 2 and tm.max_backwards_s == pytest.approx(0.015)
    assert timing(np.array([], dtype=np.int64)).count == 0
    assert timing(np.array([5])).rate_hz is None
