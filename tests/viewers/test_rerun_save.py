"""Save mode: write an .rrd with a few synthetic frames, read it back with Rerun's reader."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from tsmap.core import ConfigError, ViewerError
from tsmap.viewers import NullViewer, RerunConfig, Viewer, paths
from tsmap.viewers.rerun_viewer import DEPTH_UNITS_PER_METER, RerunViewer, colorize_disparity
from viewer_testlib import make_frame, read_rrd

N_FRAMES = 4


def _mat(values) -> np.ndarray:
    # Rerun stores 3x3 matrices column-major.
    return np.asarray(values, dtype=np.float64).reshape(3, 3).T


@pytest.fixture
def recording(tmp_path, calib):
    """An .rrd of N_FRAMES frames, a cloud at frame 2, a mesh and metrics; with the inputs."""
    path = tmp_path / "recording.rrd"
    cfg = RerunConfig(mode="save", path=str(path), image_scale=0.5, depth_scale=0.25,
                      max_map_points=50)
    inputs = [make_frame(i, calib, with_gt=True) for i in range(N_FRAMES)]
    with RerunViewer(cfg, calib, recording_name="test") as viewer:
        for i, (frame, depth, pose) in enumerate(inputs):
            viewer.log_frame(frame, depth, pose,
                             {"depth": 10.0 + i, "pose estimate": 2.0 * i, "skipped": None},
                             {"translation_m": 0.01 * i})
            if i == 2:
                pts = np.arange(300, dtype=np.float32).reshape(100, 3)
                viewer.log_map(pts, np.full((100, 3), 7, np.uint8), frame_index=i)
        verts = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], np.float64)
        viewer.log_mesh(verts, np.array([[0, 1, 2]]), np.array([[1.0, 0.0, 0.0]] * 3),
                        normals=np.array([[0.0, 0.0, -1.0]] * 3))
        viewer.log_metrics({"ate": {"rmse_m": 0.125}, "frames": N_FRAMES})
    return path, inputs, cfg


def test_entities_and_counts(recording):
    path, inputs, _ = recording
    rows = read_rrd(path)
    expected = {paths.WORLD, paths.CAMERA, paths.CAMERA_IMAGE, paths.LEFT_IMAGE,
                paths.DEPTH_CAMERA, paths.DEPTH_IMAGE, paths.DISPARITY_IMAGE,
                paths.TRAJECTORY_ESTIMATED, paths.TRAJECTORY_GROUND_TRUTH, paths.MAP_CLOUD,
                paths.MAP_MESH, paths.METRICS, paths.POSE_VALID, paths.POSE_SOURCE, "timings/depth",
                "timings/pose_estimate", "pose_error/translation_m"}
    assert expected <= set(rows)
    assert "timings/skipped" not in rows  # a non-number is dropped, not fatal
    for entity in (paths.LEFT_IMAGE, paths.DEPTH_IMAGE, paths.DISPARITY_IMAGE, paths.CAMERA,
                   paths.POSE_VALID, paths.POSE_SOURCE, "timings/depth"):
        assert [r["frame"] for r in rows[entity]] == list(range(N_FRAMES)), entity
    assert rows[paths.WORLD][0]["_static"]
    assert rows[paths.WORLD][0]["ViewCoordinates:xyz"] == [[3, 2, 5]]  # Right, Down, Forward
    assert all(r["EncodedImage:media_type"] == ["image/jpeg"] for r in rows[paths.LEFT_IMAGE])
    # Times: frame i at 0.1 * i s, as a duration (relative time stamps).
    times = [r["time"].total_seconds() for r in rows[paths.CAMERA]]
    np.testing.assert_allclose(times, [0.1 * i for i in range(N_FRAMES)], atol=1e-9)


def test_camera_pose_round_trip(recording):
    path, inputs, _ = recording
    rows = read_rrd(path)[paths.CAMERA]
    world_from_cam = inputs[2][2].world_from_cam
    row = rows[2]
    np.testing.assert_allclose(row["Transform3D:translation"][0], world_from_cam[:3, 3],
                               atol=1e-6)
    np.testing.assert_allclose(_mat(row["Transform3D:mat3x3"][0]), world_from_cam[:3, :3],
                               atol=1e-6)


def test_trajectories_and_scalars(recording):
    path, inputs, _ = recording
    rows = read_rrd(path)
    est = rows[paths.TRAJECTORY_ESTIMATED]
    # A strip needs two points: the first strip appears at frame 1, the last has every frame.
    assert [r["frame"] for r in est] == list(range(1, N_FRAMES))
    last = np.array(est[-1]["LineStrips3D:strips"][0])
    np.testing.assert_allclose(last, [p.world_from_cam[:3, 3] for _, _, p in inputs], atol=1e-6)
    gt_last = np.array(rows[paths.TRAJECTORY_GROUND_TRUTH][-1]["LineStrips3D:strips"][0])
    np.testing.assert_allclose(gt_last, [f.gt_world_from_cam[:3, 3] for f, _, _ in inputs],
                               atol=1e-6)
    assert [r["Scalars:scalars"][0] for r in rows["timings/depth"]] == [10.0, 11.0, 12.0, 13.0]
    assert [r["Scalars:scalars"][0] for r in rows[paths.POSE_VALID]] == [1.0, 0.0, 1.0, 1.0]
    assert [r["TextLog:text"][0] for r in rows[paths.POSE_SOURCE]] == ["test"] * N_FRAMES
    np.testing.assert_allclose([r["Scalars:scalars"][0] for r in rows["pose_error/translation_m"]],
                               [0.0, 0.01, 0.02, 0.03])


def test_pinholes_and_depth_values(recording, calib):
    path, inputs, cfg = recording
    rows = read_rrd(path)
    for entity, scale in ((paths.CAMERA_IMAGE, cfg.image_scale),
                          (paths.DEPTH_CAMERA, cfg.depth_scale)):
        (pin,) = rows[entity]
        assert pin["_static"]
        w, h = round(calib.width * scale), round(calib.height * scale)
        assert pin["Pinhole:resolution"][0] == [w, h]
        np.testing.assert_allclose(_mat(pin["Pinhole:image_from_camera"][0]),
                                   calib.resized(w, h).K, rtol=1e-5)
    row = rows[paths.DEPTH_IMAGE][3]
    fmt = row["DepthImage:format"][0]
    assert row["DepthImage:meter"] == [DEPTH_UNITS_PER_METER]
    # The colour-map range is in the image's units, not metres.
    assert row["DepthImage:depth_range"] == [[0.0, cfg.max_depth_m * DEPTH_UNITS_PER_METER]]
    logged = np.frombuffer(bytes(row["DepthImage:buffer"][0]), np.uint16).reshape(
        fmt["height"], fmt["width"]) / DEPTH_UNITS_PER_METER
    depth = inputs[3][1]
    k = round(1 / cfg.depth_scale)
    assert (fmt["width"], fmt["height"]) == (calib.width // k, calib.height // k)
    # Each logged pixel is the input pixel at the middle of its k x k block (within half an
    # input pixel of where the scaled Pinhole puts that pixel's centre: (u' + 0.5) k - 0.5).
    expected = np.where(depth.valid, depth.depth_m, 0)[k // 2 :: k, k // 2 :: k]
    # Quantisation to 1/256 m; invalid pixels (the left eighth) stay 0.
    np.testing.assert_allclose(logged, expected, atol=0.5 / DEPTH_UNITS_PER_METER + 1e-6)
    assert (logged[:, 0] == 0).all() and (logged[:, -1] > 0).all()


def test_left_image_and_disparity_decode(recording, calib):
    path, _, cfg = recording
    rows = read_rrd(path)
    jpeg = bytes(rows[paths.LEFT_IMAGE][0]["EncodedImage:blob"][0])
    left = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)
    assert left.shape == (round(calib.height * cfg.image_scale),
                          round(calib.width * cfg.image_scale), 3)
    np.testing.assert_allclose(left.reshape(-1, 3).mean(0), [255, 0, 255], atol=6)
    disp = cv2.imdecode(np.frombuffer(bytes(rows[paths.DISPARITY_IMAGE][0]["EncodedImage:blob"][0]),
                                      np.uint8), cv2.IMREAD_COLOR)
    assert disp[:, 0].max() < 20  # invalid -> black
    assert disp[:, -1].mean() > 60  # the largest disparity: the warm end of turbo


def test_map_mesh_metrics(recording):
    path, _, _ = recording
    rows = read_rrd(path)
    (cloud,) = rows[paths.MAP_CLOUD]
    assert cloud["frame"] == 2
    pts = np.array(cloud["Points3D:positions"])
    assert len(pts) == 50  # 100 points thinned to max_map_points by a stride of 2
    np.testing.assert_allclose(pts[1], [6, 7, 8])
    assert cloud["Points3D:colors"][0] == 0x070707FF
    (mesh,) = rows[paths.MAP_MESH]
    assert mesh["frame"] == N_FRAMES - 1
    assert len(mesh["Mesh3D:vertex_positions"]) == 3
    assert mesh["Mesh3D:triangle_indices"] == [[0, 1, 2]]
    assert mesh["Mesh3D:vertex_colors"] == [0xFF0000FF] * 3
    (metrics,) = rows[paths.METRICS]
    assert "| ate.rmse_m | 0.125 |" in metrics["TextDocument:text"][0]


def test_epoch_timestamps_use_a_timestamp_timeline(tmp_path, calib):
    path = tmp_path / "epoch.rrd"
    with RerunViewer(RerunConfig(path=str(path)), calib) as viewer:
        for i in range(2):
            frame, depth, pose = make_frame(i, calib)
            frame.timestamp_s = 1317013000.5 + i
            viewer.log_frame(frame, depth, pose, {})
    rows = read_rrd(path)[paths.CAMERA]
    stamps = [r["time"].timestamp() for r in rows]
    np.testing.assert_allclose(stamps, [1317013000.5, 1317013001.5], atol=1e-6)


def test_trajectory_is_thinned_on_long_runs(tmp_path, calib):
    path = tmp_path / "long.rrd"
    cfg = RerunConfig(path=str(path), max_trajectory_points=5)
    with RerunViewer(cfg, calib) as viewer:
        for i in range(12):
            viewer.log_frame(*make_frame(i, calib), {})
    strip = np.array(read_rrd(path)[paths.TRAJECTORY_ESTIMATED][-1]["LineStrips3D:strips"][0])
    assert len(strip) == 5
    np.testing.assert_allclose(strip[[0, -1], 2], [0.0, 11.0])  # first and last kept


def test_revised_trajectory_is_drawn_with_the_next_frame(tmp_path, calib):
    """The pose source revised earlier poses: the path drawn from the next frame on is the
    revised one plus that frame; the strips logged before stay as they were."""
    path = tmp_path / "revised.rrd"
    with RerunViewer(RerunConfig(path=str(path)), calib) as viewer:
        for i in range(3):
            viewer.log_frame(*make_frame(i, calib), {})
        revised = [np.eye(4) for _ in range(3)]
        for i, T in enumerate(revised):
            T[0, 3] = 5.0 + i
        viewer.revise_trajectory(revised)
        frame, depth, pose = make_frame(3, calib)
        viewer.log_frame(frame, depth, pose, {})
    strips = [np.array(r["LineStrips3D:strips"][0])
              for r in read_rrd(path)[paths.TRAJECTORY_ESTIMATED]]
    np.testing.assert_allclose(strips[-1][:3, 0], [5.0, 6.0, 7.0])
    np.testing.assert_allclose(strips[-1][3], pose.world_from_cam[:3, 3])
    np.testing.assert_allclose(strips[-2][:, 0], 0.0)  # as logged before the revision


def test_colorize_disparity_range_and_invalid():
    disp = np.array([[0.0, 10.0, 20.0, np.nan]], np.float32)
    out = colorize_disparity(disp, np.array([[True, True, False, True]]), 20.0)
    assert out.shape == (1, 4, 3) and out.dtype == np.uint8
    assert (out[0, [0, 2, 3]] == 0).all()  # zero disparity, masked, NaN
    assert out[0, 1].sum() > 0


def test_save_errors(tmp_path, calib):
    with pytest.raises(ViewerError, match="does not exist"):
        RerunViewer(RerunConfig(path=str(tmp_path / "missing" / "r.rrd")), calib)
    with pytest.raises(ConfigError, match="^path=None: expected the .rrd file of save mode"):
        RerunViewer(RerunConfig(mode="save", path=None), calib)


@pytest.mark.parametrize("field,value", [("mode", "window"), ("image_scale", 0.0),
                                         ("depth_scale", 1.5), ("jpeg_quality", 0),
                                         ("grpc_port", 70000), ("max_map_points", 0),
                                         ("max_depth_m", 300.0)])
def test_config_validation(field, value):
    with pytest.raises(ConfigError, match=f"^{field}=.*: expected"):
        RerunConfig(path="x.rrd", **{field: value})


def test_protocol_and_null_viewer(tmp_path, calib):
    null = NullViewer()
    assert isinstance(null, Viewer)
    frame, depth, pose = make_frame(0, calib)
    with null as v:
        assert v.log_frame(frame, depth, pose, {"depth": 1.0}) is None
        assert v.log_map(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8), 0) is None
        assert v.log_mesh(np.zeros((3, 3)), np.zeros((1, 3), int), None) is None
        assert v.log_metrics({"a": 1}) is None
    assert null.web_url is None
    viewer = RerunViewer(RerunConfig(path=str(tmp_path / "p.rrd")), calib)
    assert isinstance(viewer, Viewer)
    viewer.close()
    viewer.close()  # idempotent
    viewer.log_frame(frame, depth, pose, {})  # after close: dropped, no error
