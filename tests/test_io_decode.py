"""Decoding ROS messages to numpy: PointCloud2 layouts, image encodings, compressed images,
compressedDepth, CameraInfo, Odometry and TF — for ROS1 and ROS2 message classes alike."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from tests.test_io_fixtures import (
    T0,
    Msgs,
    compressed_depth_payload,
    depth_m,
    rgb_pixels,
    store,
    velodyne_fields,
    velodyne_points,
)
from trailmap.io.decode import (
    CorruptMessage,
    UnsupportedMessage,
    decode_camera_info,
    decode_compressed_depth,
    decode_depth,
    decode_image,
    decode_labels,
    decode_odometry,
    decode_pointcloud2,
    decode_rgb,
    decode_tf,
    pointcloud2_array,
    pointcloud2_xyz,
    relative_point_time,
)


@pytest.fixture(scope="module", params=[True, False], ids=["ros1", "ros2"])
def msgs(request) -> Msgs:
    return Msgs(store(request.param), request.param)


# ---------------------------------------------------------------------------------------------
# PointCloud2


def test_velodyne_layout_with_padding_and_nan(msgs: Msgs) -> None:
    pts = velodyne_points(3)
    msg = msgs.cloud(
        T0, "/velodyne", pts.tobytes(), velodyne_fields(msgs), width=len(pts), point_step=32
    )
    scan = decode_pointcloud2(msg)
    valid = np.isfinite(pts["x"])
    assert scan.frame_id == "velodyne"  # leading slash of ROS1 frames stripped
    assert scan.stamp_ns == T0
    assert len(scan) == valid.sum() == len(pts) - 8
    np.testing.assert_array_equal(scan.points[:, 1], pts["y"][valid])
    np.testing.assert_array_equal(scan.intensity, pts["intensity"][valid])
    np.testing.assert_array_equal(scan.ring, pts["ring"][valid])
    assert scan.ring.dtype == np.uint16
    np.testing.assert_allclose(scan.time, pts["time"][valid], rtol=1e-6)
    assert scan.points.dtype == np.float32
    # a given stamp (log time for a header without stamp) becomes the scan stamp
    assert decode_pointcloud2(msg, stamp=T0 + 7).stamp_ns == T0 + 7


def test_big_endian_float64_and_count_fields(msgs: Msgs) -> None:
    n = 50
    dt = np.dtype(
        {
            "names": ["xyz", "i", "laser_id", "t"],
            "formats": [(">f8", (3,)), ">u2", ">u1", ">u4"],
            "offsets": [0, 24, 26, 28],
            "itemsize": 36,
        }
    )
    a = np.zeros(n, dt)
    a["xyz"] = np.arange(n * 3).reshape(n, 3) * 0.5
    a["i"] = np.arange(n) * 3
    a["laser_id"] = np.arange(n) % 16
    a["t"] = np.arange(n) * 1000  # relative ns
    fields = [
        msgs.field("x", 0, 8),
        msgs.field("y", 8, 8),
        msgs.field("z", 16, 8),
        msgs.field("i", 24, 4),
        msgs.field("laser_id", 26, 2),
        msgs.field("t", 28, 6),
    ]
    msg = msgs.cloud(T0, "os", a.tobytes(), fields, width=n, point_step=36, bigendian=True)
    scan = decode_pointcloud2(msg)
    np.testing.assert_allclose(scan.points, a["xyz"].astype(np.float32))
    np.testing.assert_array_equal(scan.intensity, a["i"])
    np.testing.assert_array_equal(scan.ring, a["laser_id"])
    np.testing.assert_allclose(scan.time, a["t"] * 1e-9, rtol=1e-6)


def test_vector_field_with_count_takes_first_element(msgs: Msgs) -> None:
    n = 4
    a = np.zeros((n, 4), "<f4")
    a[:, :3] = np.arange(n * 3).reshape(n, 3)
    a[:, 3] = 9
    fields = [
        msgs.field("x", 0, 7),
        msgs.field("y", 4, 7),
        msgs.field("z", 8, 7),
        msgs.field("intensity", 12, 7, count=1),
        msgs.field("normal", 0, 7, count=3),
    ]
    scan = decode_pointcloud2(msgs.cloud(T0, "l", a.tobytes(), fields, width=n, point_step=16))
    np.testing.assert_array_equal(scan.points, a[:, :3])
    assert scan.ring is None and scan.time is None


def test_organised_cloud_with_row_padding(msgs: Msgs) -> None:
    h, w, step = 4, 5, 16
    a = np.zeros((h, w, 4), "<f4")
    a[..., 0] = np.arange(h * w).reshape(h, w)
    a[..., 1] = 1.0
    a[..., 2] = 2.0
    a[1, 2, 0] = np.nan
    rows = np.hstack([a.reshape(h, w * step // 4).view(np.uint8), np.zeros((h, 8), np.uint8)])
    fields = [msgs.field("x", 0, 7), msgs.field("y", 4, 7), msgs.field("z", 8, 7)]
    msg = msgs.cloud(
        T0, "l", rows.tobytes(), fields, width=w, height=h, point_step=step, row_step=w * step + 8
    )
    scan = decode_pointcloud2(msg)
    assert len(scan) == h * w - 1
    expect = a[..., 0].reshape(-1)
    np.testing.assert_array_equal(scan.points[:, 0], expect[np.isfinite(expect)])


def test_absolute_timestamps_become_relative_seconds() -> None:
    stamp = T0 + 123_456_789
    abs_ns = (stamp + np.arange(10) * 1_000_000).astype(np.uint64)
    np.testing.assert_allclose(relative_point_time(abs_ns, stamp), np.arange(10) * 1e-3, atol=1e-7)
    abs_s = stamp * 1e-9 + np.arange(10) * 1e-3
    np.testing.assert_allclose(relative_point_time(abs_s, stamp), np.arange(10) * 1e-3, atol=2e-6)
    rel = np.linspace(-0.1, 0.0, 10, dtype=np.float32)
    np.testing.assert_allclose(relative_point_time(rel, stamp), rel)


def test_cloud_errors(msgs: Msgs) -> None:
    fields = [msgs.field("x", 0, 7), msgs.field("y", 4, 7), msgs.field("z", 8, 7)]
    short = msgs.cloud(T0, "l", b"\0" * 100, fields, width=10, point_step=12)
    with pytest.raises(CorruptMessage, match="bytes"):
        decode_pointcloud2(short)
    beyond = [msgs.field("x", 0, 7), msgs.field("y", 4, 7), msgs.field("z", 10, 7)]
    with pytest.raises(CorruptMessage, match="point_step"):
        decode_pointcloud2(msgs.cloud(T0, "l", b"\0" * 120, beyond, width=10, point_step=12))
    noxyz = [msgs.field("a", 0, 7)]
    with pytest.raises(UnsupportedMessage, match="x/y/z"):
        decode_pointcloud2(msgs.cloud(T0, "l", b"\0" * 40, noxyz, width=10, point_step=4))


@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_cloud_written_by_the_writer_decodes_through_one_view(tmp_path, fmt: str) -> None:
    # The simulator's layout (22-byte points, unaligned fields), written and read back by the
    # project's own writer and reader, with NaN returns.
    from trailmap.io.reader import open_log
    from trailmap.io.writer import LogWriter, pointcloud2_msg
    from trailmap.sim.messages import POINT_DTYPE

    rng = np.random.default_rng(3)
    n = 5000
    a = np.zeros(n, POINT_DTYPE)
    for c in "xyz":
        a[c] = rng.normal(0.0, 10.0, n)
    a["x"][::97] = np.nan
    a["intensity"] = rng.uniform(0, 255, n)
    a["ring"] = np.arange(n) % 32
    a["time"] = np.linspace(0.0, 0.1, n)
    path = tmp_path / ("c.mcap" if fmt == "mcap" else "c.bag")
    with LogWriter(path) as w:
        w.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", T0,
                pointcloud2_msg(T0, "velodyne", a))  # fmt: skip
    with open_log(path) as r:
        msg = next(iter(r.messages(["/velodyne_points"]))).msg
    arr = pointcloud2_array(msg)
    view = pointcloud2_xyz(arr)
    assert view is not None and view.shape == (n, 3) and np.shares_memory(view, arr)
    scan = decode_pointcloud2(msg)
    ok = np.isfinite(a["x"])
    expect = np.stack([a["x"], a["y"], a["z"]], axis=1)[ok]
    np.testing.assert_array_equal(scan.points, expect)
    assert scan.points.dtype == np.float32 and scan.points.flags.c_contiguous
    assert scan.points.flags.writeable  # a copy, not a view of the message buffer
    np.testing.assert_array_equal(scan.intensity, a["intensity"][ok])
    np.testing.assert_array_equal(scan.ring, a["ring"][ok])
    np.testing.assert_array_equal(scan.time, a["time"][ok])
    assert scan.stamp_ns == T0 and scan.frame_id == "velodyne"


@pytest.mark.parametrize("layout", ["padded", "shuffled", "float64"])
def test_cloud_with_a_non_default_layout(msgs: Msgs, layout: str) -> None:
    # padded: leading padding, xyz at offset 8, a 48-byte point_step (one view);
    # shuffled: z, x, y at offsets 0, 4, 12 (not consecutive: one column per axis);
    # float64: consecutive float64 xyz after an intensity (one view, converted to float32).
    n = 257
    rng = np.random.default_rng(5)
    xyz = rng.normal(0.0, 20.0, (n, 3))
    xyz[5, 2] = np.inf
    ftype, offsets, step = {
        "padded": ("<f4", (8, 12, 16), 48),
        "shuffled": ("<f4", (4, 12, 0), 20),
        "float64": ("<f8", (4, 12, 20), 28),
    }[layout]
    names, formats, offs = ["x", "y", "z"], [ftype] * 3, list(offsets)
    names.append("intensity")
    formats.append("<f4")
    offs.append(0 if layout == "float64" else step - 4)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offs, "itemsize": step})
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = xyz.T
    a["intensity"] = np.arange(n)
    code = 8 if ftype == "<f8" else 7
    fields = [msgs.field(c, o, code) for c, o in zip("xyz", offsets, strict=True)]
    fields.append(msgs.field("intensity", offs[3], 7))
    msg = msgs.cloud(T0, "l", a.tobytes(), fields, width=n, point_step=step)
    view = pointcloud2_xyz(pointcloud2_array(msg))
    assert (view is None) == (layout == "shuffled")
    scan = decode_pointcloud2(msg)
    ok = np.isfinite(xyz).all(axis=1)
    np.testing.assert_array_equal(scan.points, xyz[ok].astype(np.float32))
    np.testing.assert_array_equal(scan.intensity, np.arange(n)[ok])
    assert scan.points.dtype == np.float32 and len(scan) == n - 1


def test_70k_point_scan_decodes_in_a_few_ms(msgs: Msgs) -> None:
    n = 70_000
    dt = velodyne_points(0).dtype
    a = np.zeros(n, dt)
    a["x"] = np.random.default_rng(0).normal(size=n)
    msg = msgs.cloud(T0, "velodyne", a.tobytes(), velodyne_fields(msgs), width=n, point_step=32)
    decode_pointcloud2(msg)
    t0 = time.perf_counter()
    for _ in range(5):
        scan = decode_pointcloud2(msg)
    per_scan = (time.perf_counter() - t0) / 5
    assert len(scan) == n
    assert per_scan < 0.05, f"{per_scan * 1e3:.1f} ms per 70k-point scan"


# ---------------------------------------------------------------------------------------------
# Images


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
@pytest.mark.parametrize("pad", [0, 7])
def test_colour_encodings_come_out_rgb(msgs: Msgs, encoding: str, pad: int) -> None:
    rgb = rgb_pixels(2)
    arr = rgb[:, :, ::-1] if encoding.startswith("bgr") else rgb
    if encoding.endswith("a8"):
        arr = np.dstack([arr, np.full(rgb.shape[:2], 200, np.uint8)])
    msg = msgs.image(T0, "cam", np.ascontiguousarray(arr), encoding, pad=pad)
    out = decode_rgb(msg)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out, rgb)
    np.testing.assert_array_equal(decode_image(msg), rgb)


def test_mono_encodings(msgs: Msgs) -> None:
    g8 = (np.arange(18 * 32).reshape(18, 32) % 256).astype(np.uint8)
    np.testing.assert_array_equal(decode_image(msgs.image(T0, "c", g8, "mono8", pad=3)), g8)
    grey = decode_rgb(msgs.image(T0, "c", g8, "mono8"))
    assert grey.shape == (18, 32, 3) and grey.dtype == np.uint8
    np.testing.assert_array_equal(grey, np.dstack([g8, g8, g8]))
    g16 = (np.arange(18 * 32).reshape(18, 32) * 97).astype(np.uint16)
    for big in (False, True):
        msg16 = msgs.image(T0, "c", g16, "mono16", pad=2, bigendian=big)
        out = decode_image(msg16)
        assert out.dtype == np.uint16
        np.testing.assert_array_equal(out, g16)
        with pytest.raises(UnsupportedMessage, match="8-bit"):
            decode_rgb(msg16)  # "uint8 RGB": 16-bit grey is not a colour image
    png16 = cv2.imencode(".png", g16)[1].tobytes()
    with pytest.raises(UnsupportedMessage, match="8-bit"):
        decode_rgb(msgs.compressed(T0, "c", png16, "mono16; png compressed"))


def test_depth_32fc1_and_16uc1(msgs: Msgs) -> None:
    d = depth_m(1)
    out = decode_depth(msgs.image(T0, "c", d, "32FC1", pad=4))
    assert out.dtype == np.float32
    assert np.isnan(out[0, 0]) and np.isnan(out[1, 1])  # NaN and +inf -> NaN
    ok = np.isfinite(d)
    np.testing.assert_array_equal(out[ok], d[ok])
    big = decode_depth(msgs.image(T0, "c", d, "32FC1", bigendian=True))
    np.testing.assert_array_equal(big[ok], d[ok])
    mm = np.where(ok, np.nan_to_num(d, posinf=0.0) * 1000, 0).astype(np.uint16)
    out16 = decode_depth(msgs.image(T0, "c", mm, "16UC1"))
    assert np.isnan(out16[0, 0]) and np.isnan(out16[1, 1])  # 0 mm -> NaN
    np.testing.assert_allclose(out16[ok], mm[ok] / 1000.0, rtol=1e-6)


def test_image_errors(msgs: Msgs) -> None:
    img = msgs.image(T0, "c", rgb_pixels(0), "rgb8")
    img.data = img.data[:-10]
    with pytest.raises(CorruptMessage, match="bytes"):
        decode_rgb(img)
    bayer = msgs.image(T0, "c", rgb_pixels(0)[:, :, 0], "mono8")
    bayer.encoding = "bayer_rggb8"
    with pytest.raises(UnsupportedMessage, match="bayer_rggb8"):
        decode_rgb(bayer)


def test_compressed_jpeg_png_and_labels(msgs: Msgs) -> None:
    rgb = rgb_pixels(1)
    png = cv2.imencode(".png", rgb[:, :, ::-1])[1].tobytes()
    out = decode_rgb(msgs.compressed(T0, "c", png, "bgr8; png compressed bgr8"))
    np.testing.assert_array_equal(out, rgb)
    smooth = np.zeros((18, 32, 3), np.uint8)
    smooth[..., 0] = 200  # red in RGB
    jpg = cv2.imencode(".jpg", smooth[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    out = decode_rgb(msgs.compressed(T0, "c", jpg, "rgb8; jpeg compressed bgr8"))
    assert abs(int(out[..., 0].mean()) - 200) < 4 and out[..., 2].mean() < 4
    labels = (np.arange(18 * 32).reshape(18, 32) % 8).astype(np.uint8)
    lab_png = cv2.imencode(".png", labels)[1].tobytes()
    np.testing.assert_array_equal(decode_labels(msgs.compressed(T0, "c", lab_png, "png")), labels)
    with pytest.raises(CorruptMessage):
        decode_rgb(msgs.compressed(T0, "c", b"not an image", "jpeg"))


def test_compressed_depth_32fc1_inverse_quantisation(msgs: Msgs) -> None:
    d = depth_m(0)
    payload = compressed_depth_payload(d, "32FC1")
    out = decode_compressed_depth(msgs.compressed(T0, "c", payload, "32FC1; compressedDepth png"))
    ok = np.isfinite(d)
    assert np.isnan(out[~ok]).all()
    # inverse-depth quantisation error grows with depth^2 / (z0 (z0+1)): < 1 mm below 3 m
    np.testing.assert_allclose(out[ok], d[ok], atol=3e-3 * d[ok].max() ** 2)
    assert np.abs(out[ok] - d[ok]).max() > 0  # genuinely quantised, not passed through


def test_compressed_depth_16uc1(msgs: Msgs) -> None:
    mm = (np.arange(18 * 32).reshape(18, 32) * 5).astype(np.uint16)
    payload = compressed_depth_payload(mm.astype(np.float32), "16UC1")
    out = decode_depth(msgs.compressed(T0, "c", payload, "16UC1; compressedDepth"))
    assert np.isnan(out[0, 0])
    np.testing.assert_allclose(out.reshape(-1)[1:], mm.reshape(-1)[1:] / 1000.0, rtol=1e-6)
    with pytest.raises(CorruptMessage):
        decode_depth(msgs.compressed(T0, "c", b"\0" * 8, "32FC1; compressedDepth"))
    with pytest.raises(UnsupportedMessage, match="RVL"):
        decode_depth(msgs.compressed(T0, "c", payload, "16UC1; compressedDepth rvl"))


# ---------------------------------------------------------------------------------------------
# CameraInfo, Odometry, TF


def test_camera_info_ros1_and_ros2_names(msgs: Msgs) -> None:
    k = decode_camera_info(msgs.camera_info(T0, "/zed_left", 640, 360, 500.0))
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (640, 360, 500.0, 500.0, 320.0, 180.0)
    assert k.frame_id == "zed_left" and k.d[1] == -0.02
    zero = msgs.camera_info(T0, "c", 640, 360, 0.0)
    with pytest.raises(UnsupportedMessage, match="calibrated"):
        decode_camera_info(zero)


def test_odometry_and_tf(msgs: Msgs) -> None:
    pose = decode_odometry(msgs.odometry(T0 + 5, "odom", "odom_mapping", (1, 2, 3), (0, 0, 0, 1)))
    assert pose.stamp_ns == T0 + 5 and pose.frame_id == "odom"
    assert pose.child_frame_id == "odom_mapping"
    np.testing.assert_array_equal(pose.position, [1, 2, 3])
    tf = decode_tf(
        msgs.tf(
            T0,
            [
                ("base_link", "velodyne", (0, 0, 1), (0, 0, 0, 1)),
                ("/base_link", "/cam", (1, 0, 0), (0, 0, 1, 0)),
            ],
        )
    )
    assert [(p.frame_id, p.child_frame_id) for p in tf] == [
        ("base_link", "velodyne"),
        ("base_link", "cam"),
    ]
    np.testing.assert_array_equal(tf[1].quaternion, [0, 0, 1, 0])
