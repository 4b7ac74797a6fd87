"""Camera model vs cv2.projectPoints for every coefficient count; readers for both formats."""

import math

import cv2
import numpy as np
import pytest

from flangecal.camera import CameraModel, read_camera
from flangecal.errors import InputError

K = np.array([[1800.0, 0.0, 643.2], [0.0, 1795.0, 478.9], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_projection_matches_opencv(n):
    rng = np.random.default_rng(n)
    dist = rng.normal(scale=0.03, size=n)
    if n >= 8:
        dist[5:8] *= 0.2
    cam = CameraModel(K, dist, 1280, 960)
    P = np.column_stack([rng.uniform(-150, 150, (200, 2)), rng.uniform(280, 600, 200)])
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(cam.project(P), ref[:, 0], atol=1e-9)


@pytest.mark.parametrize("n", [5, 8, 14])
def test_undistort_inverts_distort(n):
    rng = np.random.default_rng(10 + n)
    dist = rng.normal(scale=0.03, size=n)
    cam = CameraModel(K, dist, 1280, 960)
    xn = rng.uniform(-0.35, 0.35, (500, 2))
    px = cam.distort(xn)
    np.testing.assert_allclose(cam.undistort(px), xn, atol=1e-11)
    J = cam.distort_jacobian(xn[:3])
    h = 1e-6
    num = (cam.distort(xn[:3] + [h, 0]) - cam.distort(xn[:3] - [h, 0])) / (2 * h)
    np.testing.assert_allclose(J[:, :, 0], num, rtol=1e-6)


def test_undistort_matches_opencv():
    dist = np.array([-0.15, 0.08, 0.001, -0.0008, -0.01])
    cam = CameraModel(K, dist, 1280, 960)
    px = np.random.default_rng(1).uniform([0, 0], [1280, 960], (100, 2))
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14))
    np.testing.assert_allclose(cam.undistort(px), ref[:, 0], atol=1e-8)


def test_opencv_filestorage_round_trip(tmp_path):
    dist = np.array([-0.12, 0.05, 0.0005, -0.0003, 0.002])
    path = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 960)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", dist.reshape(1, -1))
    fs.release()
    cam = read_camera(path)
    np.testing.assert_allclose(cam.K, K)
    np.testing.assert_allclose(cam.dist, dist)
    assert (cam.width, cam.height) == (1280, 960)
    # our writer produces the OpenCV 4 header, which both we and cv2 read
    path2 = tmp_path / "cam2.yaml"
    path2.write_text(cam.to_opencv_yaml())
    assert path2.read_text().startswith("%YAML:1.0")
    np.testing.assert_allclose(read_camera(path2).dist, dist)
    fs = cv2.FileStorage(str(path2), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), K)


def test_dist_coeffs_alias_and_ros_camera_info(tmp_path):
    p = tmp_path / "ros.yaml"
    p.write_text(
        "image_width: 1024\nimage_height: 768\ncamera_name: cam\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1500, 0, 512, 0, 1500, 384, 0, 0, 1]\n"
        "distortion_model: rational_polynomial\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 8\n  data: [-0.1, 0.01, 0, 0, 0, 0.01, 0, 0]\n")
    cam = read_camera(p)
    assert cam.dist.size == 8 and cam.width == 1024
    p2 = tmp_path / "alias.yaml"
    p2.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
                  "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
                  "   data: [ 800., 0., 320., 0., 800., 240., 0., 0., 1. ]\n"
                  "dist_coeffs: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n"
                  "   data: [ 0.1, 0., 0., 0. ]\n")
    assert read_camera(p2).dist.tolist() == [0.1, 0, 0, 0]


@pytest.mark.parametrize("text, match", [
    ("image_width: 10\nimage_height: 10\n", "camera_matrix"),
    ("camera_matrix: [1, 0, 0, 0, 1, 0, 0, 0, 1]\ndistortion_coefficients: [0, 0, 0]\n"
     "image_width: 10\nimage_height: 10\n", "4, 5, 8, 12 or 14"),
    ("camera_matrix: [1, 0, 0, 0, 1, 0, 0, 0, 1]\ndistortion_coefficients: [0, 0, 0, .nan]\n"
     "image_width: 10\nimage_height: 10\n", "NaN"),
    ("camera_matrix: [1, 0, 0, 0, 1, 0, 0, 0, 1]\ndistortion_coefficients: [0, 0, 0, 0]\n"
     "image_height: 10\n", "image_width"),
    ("camera_matrix: [1, 0, 0\n", "not valid YAML"),
    ("- 1\n- 2\n", "mapping"),
    ("camera_matrix: {rows: 3, cols: 3, dt: x, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
     "distortion_coefficients: [0, 0, 0, 0]\nimage_width: 10\nimage_height: 10\n",
     "camera_matrix.dt' is 'x', expected an OpenCV element type"),
])
def test_bad_camera_files(tmp_path, text, match):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as exc:
        read_camera(p)
    assert "bad.yaml" in str(exc.value)


def test_missing_camera_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_camera(tmp_path / "nope.yaml")


def test_image_size_check():
    cam = CameraModel(K, np.zeros(5), 1280, 960)
    cam.check_image_size((960, 1280, 3), "a.png")
    with pytest.raises(InputError, match="1024×768"):
        cam.check_image_size((768, 1024), "a.png")


def test_undistort_from_a_start_near_the_solution_is_the_lens_inverse():
    """Edge points a few px from model points of known normalised coordinates, undistorted from
    there: the lens model's inverse (checked by distorting back, an independent path, and
    against undistort without a start), across the image; points without a start and a lens without
    distortion take the plain path."""
    from flangecal.sim.poses import default_camera

    camera = default_camera(1280, 960)
    rng = np.random.default_rng(17)
    model_norm = np.column_stack([rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.38, 0.38, 400)])
    model_px = camera.distort(model_norm)
    edge_px = model_px + rng.uniform(-3.5, 3.5, model_px.shape)  # searched within ±3.5 px
    start = model_norm + camera.pinhole_normalize(edge_px) - camera.pinhole_normalize(model_px)
    start[:5] = np.nan
    got = camera.undistort(edge_px, start=start)
    assert np.all(np.isfinite(got))
    assert np.abs(camera.distort(got) - edge_px).max() < 1e-8
    np.testing.assert_allclose(got, camera.undistort(edge_px), rtol=0, atol=1e-12)
    pinhole = CameraModel(camera.K, np.zeros(5), camera.width, camera.height)
    np.testing.assert_array_equal(pinhole.undistort(edge_px, start=start),
                                  pinhole.pinhole_normalize(edge_px))


ROS_CAMERA = ("image_width: 1280\nimage_height: 960\ncamera_name: cam\n"
              "camera_matrix:\n  rows: 3\n  cols: 3\n"
              "  data: [{fx}, 0, {cx}, 0, {fx}, 480, 0, 0, 1]\n"
              "distortion_model: {model}\n"
              "distortion_coefficients:\n  rows: 1\n  cols: {n}\n  data: {dist}\n")


@pytest.mark.parametrize("model, dist", [("plumb_bob", [-0.1, 0.01, 0, 0, 0.001]),
                                         ("rational_polynomial", [-0.1, 0.01, 0, 0, 0, 0.01, 0, 0]),
                                         ("rational_polynomial", [-0.1, 0.01, 0, 0, 0.001]),
                                         ("plumb_bob", [-0.1, 0.01, 0, 0]),
                                         ("plumb_bob", [])])
def test_ros_camera_info_models_agreeing_with_their_coefficients(tmp_path, model, dist):
    p = tmp_path / "ros.yaml"
    p.write_text(ROS_CAMERA.format(fx=1600, cx=640, model=model, n=len(dist), dist=dist))
    cam = read_camera(p)
    assert cam.dist.size == (len(dist) or 5) and np.all(cam.dist[len(dist):] == 0)


def test_plausible_extremes_of_real_cameras_are_read(tmp_path):
    """The unit checks leave real cameras alone: a 150° wide-angle lens (fx = w / 2 / tan 75°,
    about 0.13 w), a principal point on the image border (an off-axis crop)."""
    p = tmp_path / "wide.yaml"
    fx = 640 / math.tan(math.radians(75.0))
    p.write_text(ROS_CAMERA.format(fx=fx, cx=1280, model="plumb_bob", n=5, dist=[0.0] * 5))
    cam = read_camera(p)
    assert cam.K[0, 0] == pytest.approx(fx) and cam.K[0, 2] == 1280
    p.write_text(ROS_CAMERA.format(fx=0.08 * 1280, cx=640, model="plumb_bob", n=5,
                                   dist=[0.0] * 5))
    with pytest.raises(InputError, match="fx = 102.4 px is implausibly small"):
        read_camera(p)


def test_a_folding_distortion_model_is_refused_and_a_corner_fold_only_warned(caplog):
    from flangecal.camera import check_distortion_invertible
    K = np.array([[1600.0, 0, 640], [0, 1600.0, 480], [0, 0, 1]])
    # a real barrel lens (the default simulated one, and k1 = -0.5 whose radius peaks at
    # 0.544 beyond the corner's 0.5) is invertible over the image
    check_distortion_invertible(CameraModel(K, np.array([-0.5, 0, 0, 0, 0]), 1280, 960), "c")
    # r(1 + k1 r²) peaks at r = 1/sqrt(-3 k1): k1 = -160 folds 0.046 from the axis (74 px)
    with pytest.raises(InputError, match=r"c: the distortion coefficients fold the image .*"
                                         r"normalised radius 0\.05"):
        check_distortion_invertible(CameraModel(K, np.array([-160.0, 0, 0, 0, 0]), 1280, 960),
                                    "c")
    # k1 = -0.73: the fold at r = 0.676, 721 px from the centre of an 800 px half-diagonal
    # (0.90 of it; the rays along x and y leave the image first): only the corners, a warning
    with caplog.at_level("WARNING", logger="flangecal.camera"):
        check_distortion_invertible(CameraModel(K, np.array([-0.73, 0, 0, 0, 0]), 1280, 960),
                                    "c")
    assert "fold the image" in caplog.text
    # k1 = -4: the fold 308 px out (0.38 of the half-diagonal), in the middle of the image
    with pytest.raises(InputError, match="fold the image"):
        check_distortion_invertible(CameraModel(K, np.array([-4.0, 0, 0, 0, 0]), 1280, 960),
                                    "c")
    # a wide-angle plumb_bob fit whose k3 folds it 90 px from the left and right edges (0.74 of
    # the half-diagonal) still reads, with a warning
    caplog.clear()
    wide = np.array([[600.0, 0, 640], [0, 600.0, 360], [0, 0, 1]])
    with caplog.at_level("WARNING", logger="flangecal.camera"):
        check_distortion_invertible(
            CameraModel(wide, np.array([-0.3, 0.1, 0.001, -0.001, -0.02]), 1280, 720), "c")
    assert "fold the image" in caplog.text


def test_quoted_image_size_is_read(tmp_path):
    p = tmp_path / "cam.yaml"
    p.write_text('image_width: "1024"\nimage_height: "768"\n'
                 "camera_matrix: [1500, 0, 512, 0, 1500, 384, 0, 0, 1]\n"
                 "distortion_coefficients: [0, 0, 0, 0, 0]\n")
    cam = read_camera(p)
    assert (cam.width, cam.height) == (1024, 768)
    p.write_text(p.read_text().replace('"1024"', '"wide"'))
    with pytest.raises(InputError, match="image_width.*positive whole number"):
        read_camera(p)
