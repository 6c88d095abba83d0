import re

import numpy as np
import pytest
import torch

from geomvs.io import MVSCamera, read_cam_txt, write_cam_txt

# Written as the MVSNet tools do: str(value) + " " per number (trailing spaces), blank lines
# between the blocks, DTU-like numbers.
DTU_TRAIN = (
    "extrinsic\n"
    "0.970263 0.00747983 0.241939 -191.02 \n"
    "-0.0147429 0.999493 0.0282234 3.28832 \n"
    "-0.241605 -0.030951 0.969881 22.5401 \n"
    "0.0 0.0 0.0 1.0 \n"
    "\n"
    "intrinsic\n"
    "361.54125 0.0 82.900625 \n"
    "0.0 360.3975 66.383875 \n"
    "0.0 0.0 1.0 \n"
    "\n"
    "425.0 2.5 \n"
)
EXTRINSIC = np.array(
    [
        [0.970263, 0.00747983, 0.241939, -191.02],
        [-0.0147429, 0.999493, 0.0282234, 3.28832],
        [-0.241605, -0.030951, 0.969881, 22.5401],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
INTRINSIC = np.array([[361.54125, 0.0, 82.900625], [0.0, 360.3975, 66.383875], [0.0, 0.0, 1.0]])


def _with_depth_line(depth_line):
    return DTU_TRAIN.replace("425.0 2.5 \n", depth_line + "\n")


def test_read_dtu_two_values(tmp_path):
    path = tmp_path / "00000000_cam.txt"
    path.write_text(DTU_TRAIN)
    cam = read_cam_txt(path)
    assert isinstance(cam, MVSCamera)
    assert cam.extrinsic.shape == (4, 4) and cam.extrinsic.dtype == np.float64
    assert cam.intrinsic.shape == (3, 3) and cam.intrinsic.dtype == np.float64
    np.testing.assert_array_equal(cam.extrinsic, EXTRINSIC)
    np.testing.assert_array_equal(cam.intrinsic, INTRINSIC)
    assert cam.depth == (425.0, 2.5)
    assert cam.depth_min == 425.0 and cam.depth_interval == 2.5
    assert cam.depth_num is None and cam.depth_max is None


def test_read_three_values(tmp_path):
    path = tmp_path / "cam.txt"
    path.write_text(_with_depth_line("425 2.5 192 "))
    cam = read_cam_txt(path)
    assert cam.depth == (425.0, 2.5, 192.0)
    assert cam.depth_num == 192 and isinstance(cam.depth_num, int)
    assert cam.depth_max is None


def test_read_four_values(tmp_path):
    path = tmp_path / "cam.txt"
    path.write_text(_with_depth_line("0.515625 0.00385 192 1.254825"))
    cam = read_cam_txt(path)
    assert cam.depth == (0.515625, 0.00385, 192.0, 1.254825)
    assert (cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max) == (0.515625, 0.00385, 192, 1.254825)


def test_tanks_and_temples_two_values_are_raw(tmp_path):
    # cams_1/ files carry "depth_min depth_max": the reader cannot tell, so the numbers come back as they are.
    path = tmp_path / "cam.txt"
    path.write_text(_with_depth_line("0.515625 1.254825"))
    assert read_cam_txt(path).depth == (0.515625, 1.254825)


def test_tolerant_whitespace(tmp_path):
    messy = "\r\n".join(
        ["  extrinsic  ", "0.970263\t0.00747983   0.241939 -191.02", "-0.0147429 0.999493 0.0282234 3.28832",
         "-0.241605 -0.030951 0.969881 22.5401", "0 0 0 1", "intrinsic", "361.54125 0 82.900625",
         "0 360.3975 66.383875", "", "", "0 0 1", "425   2.5", "", "  ", ""]
    )
    path = tmp_path / "cam.txt"
    path.write_text(messy, newline="")
    cam = read_cam_txt(path)
    np.testing.assert_array_equal(cam.extrinsic, EXTRINSIC)
    np.testing.assert_array_equal(cam.intrinsic, INTRINSIC)
    assert cam.depth == (425.0, 2.5)


@pytest.mark.parametrize("depth", [(425.0, 2.5), (425.0, 2.5, 192), (0.1, 1e-3, 64, 0.164), (1.0, 2.0)])
def test_round_trip(tmp_path, depth):
    rng = np.random.default_rng(0)
    extrinsic = np.eye(4)
    extrinsic[:3] = rng.standard_normal((3, 4)) * 100
    intrinsic = np.array([[rng.uniform(100, 3000), 0.0, 321.123456789], [0.0, 2883.18, 619.071], [0.0, 0.0, 1.0]])
    path = tmp_path / "cam.txt"
    write_cam_txt(path, extrinsic, intrinsic, depth)
    cam = read_cam_txt(path)
    np.testing.assert_array_equal(cam.extrinsic, extrinsic)
    np.testing.assert_array_equal(cam.intrinsic, intrinsic)
    assert cam.depth == tuple(float(d) for d in depth)


def test_write_published_layout(tmp_path):
    path = tmp_path / "cam.txt"
    write_cam_txt(path, torch.tensor(EXTRINSIC), torch.tensor(INTRINSIC), [425.0, 2.5, 192.0, 933.8])
    lines = path.read_text().split("\n")
    assert lines[0] == "extrinsic"
    assert lines[1] == "0.970263 0.00747983 0.241939 -191.02"
    assert lines[4] == "0.0 0.0 0.0 1.0"
    assert lines[5] == ""
    assert lines[6] == "intrinsic"
    assert lines[7] == "361.54125 0.0 82.900625"
    assert lines[10] == ""
    assert lines[11] == "425.0 2.5 192 933.8"
    assert lines[12:] == [""]


def test_write_accepts_torch_float32(tmp_path):
    path = tmp_path / "cam.txt"
    ext = torch.eye(4, requires_grad=True)
    write_cam_txt(path, ext, torch.eye(3), (1, 2))
    cam = read_cam_txt(path)
    np.testing.assert_array_equal(cam.extrinsic, np.eye(4))
    assert cam.depth == (1.0, 2.0)


def _lines(text):
    return text.split("\n")


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda ls: ["extrinsics"] + ls[1:], "line 1: expected 'extrinsic'"),
        (lambda ls: ls[:2] + ["-0.0147429 0.999493 0.0282234"] + ls[3:], "line 3: expected 4 numbers"),
        (lambda ls: ls[:3] + ["-0.241605 -0.030951 0.969881 22.5401 7"] + ls[4:], "line 4: expected 4 numbers"),
        (lambda ls: ls[:4] + ["0.0 0.0 zero 1.0"] + ls[5:], "line 5: expected numbers"),
        (lambda ls: ls[:4] + ["0.0 0.0 nan 1.0"] + ls[5:], "line 5: expected finite numbers"),
        (lambda ls: ls[:6] + ["intrinsics"] + ls[7:], "line 7: expected 'intrinsic'"),
        (lambda ls: ls[:9] + ["0.0 360.3975"] + ls[10:], "line 10: expected 3 numbers"),
        (lambda ls: ls[:11] + ["425.0"] + ls[12:], "line 12: expected 2 to 4 numbers"),
        (lambda ls: ls[:11] + ["425.0 2.5 192 935 1"] + ls[12:], "line 12: expected 2 to 4 numbers"),
        (lambda ls: ls[:11] + ["425.0 2.5 192.5"] + ls[12:], "line 12: expected depth_num"),
        (lambda ls: ls[:11] + ["425.0 2.5 0 935"] + ls[12:], "line 12: expected depth_num"),
        (lambda ls: ls[:11], "line 11: expected the depth line"),  # the file ends after line 10
        (lambda ls: ls[:8], "line 9: expected 3 numbers"),
        (lambda ls: ls[:12] + ["", "extra stuff"], "line 14: expected the end of the file"),
        (lambda ls: [], "line 1: expected 'extrinsic', found the end of the file"),
    ],
)
def test_malformed(tmp_path, mutate, message):
    path = tmp_path / "broken_cam.txt"
    path.write_text("\n".join(mutate(_lines(DTU_TRAIN))))
    with pytest.raises(ValueError, match=re.escape(str(path)) + ": " + re.escape(message)):
        read_cam_txt(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_cam_txt(tmp_path / "nope_cam.txt")


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda ls: ls[:7] + ["0.0 0.0 82.900625"] + ls[8:],  # zero focal length
         "lines 8-10: expected an invertible intrinsic K (non-zero focal lengths), got [[0.0, 0.0, 82.900625], "
         "[0.0, 360.3975, 66.383875], [0.0, 0.0, 1.0]]"),
        (lambda ls: ls[:7] + ["0 0 0", "0 0 0", "0 0 0"] + ls[10:],
         "lines 8-10: expected an invertible intrinsic K (non-zero focal lengths), got [[0.0, 0.0, 0.0], "
         "[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]"),
        (lambda ls: ls[:4] + ["0.0 0.0 0.0 0.0"] + ls[5:],
         "line 5: expected the last row of the extrinsic to be 0 0 0 1, got [0.0, 0.0, 0.0, 0.0]"),
        (lambda ls: ls[:4] + ["0.0 0.0 0.0 2.0"] + ls[5:],
         "line 5: expected the last row of the extrinsic to be 0 0 0 1, got [0.0, 0.0, 0.0, 2.0]"),
        (lambda ls: ["extrinsic", "1 0 0 5", "2 0 0 6", "0 0 1 7"] + ls[4:],  # rank 2
         "lines 2-4: expected an invertible rotation block (3x3 upper left), got [[1.0, 0.0, 0.0], "
         "[2.0, 0.0, 0.0], [0.0, 0.0, 1.0]]"),
        (lambda ls: ls[:11] + ["0.0 2.5"], "line 12: expected a positive depth_min (1st number), got '0.0 2.5'"),
        (lambda ls: ls[:11] + ["-425.0 2.5 192 935"],
         "line 12: expected a positive depth_min (1st number), got '-425.0 2.5 192.0 935.0'"),
        (lambda ls: ls[:11] + ["425.0 0 192"],
         "line 12: expected a positive depth_interval (2nd number), got '425.0 0.0 192.0'"),
        (lambda ls: ls[:11] + ["425.0 2.5 192 425.0"],
         "line 12: expected depth_max (4th number) above depth_min (1st), got '425.0 2.5 192.0 425.0'"),
        (lambda ls: ls[:11] + ["425.0 2.5 192 300.0"],
         "line 12: expected depth_max (4th number) above depth_min (1st), got '425.0 2.5 192.0 300.0'"),
    ],
)
def test_cameras_that_cannot_project_are_refused(tmp_path, mutate, message):
    path = tmp_path / "broken_cam.txt"
    path.write_text("\n".join(mutate(_lines(DTU_TRAIN))))
    with pytest.raises(ValueError) as error:
        read_cam_txt(path)
    assert str(error.value) == f"{path}: {message}"


def test_a_reader_that_needs_no_depth_range_accepts_the_official_outputs_zero_line(tmp_path):
    """The official test.py writes its output cameras with the depth line '0.0 0.0 0.0 0.0' (cam[1][3] is 0)."""
    path = tmp_path / "00000000_cam.txt"
    path.write_text("\n".join(_lines(DTU_TRAIN)[:11] + ["0.0 0.0 0.0 0.0"]) + "\n")
    with pytest.raises(ValueError, match="line 12: expected a positive depth_min"):
        read_cam_txt(path)
    camera = read_cam_txt(path, depth_range=False)
    assert camera.depth == (0.0, 0.0, 0.0, 0.0)
    original = tmp_path / "original_cam.txt"
    original.write_text(DTU_TRAIN)
    np.testing.assert_array_equal(camera.intrinsic, read_cam_txt(original).intrinsic)
    np.testing.assert_array_equal(camera.extrinsic, read_cam_txt(original).extrinsic)
    # The camera itself is still checked.
    path.write_text("\n".join(_lines(DTU_TRAIN)[:4] + ["0 0 0 2"] + _lines(DTU_TRAIN)[5:11] + ["0 0 0 0"]))
    with pytest.raises(ValueError, match="last row"):
        read_cam_txt(path, depth_range=False)


@pytest.mark.parametrize(
    "extrinsic_rows,intrinsic_rows,depth_line",
    [
        # A rotation written to 6 digits, as DTU's, is orthonormal to about 1e-6 only.
        (None, None, "425.0 2.5 192 933.8"),
        # A long telephoto focal length (condition about 1e5) and a scaled rotation still project.
        (None, ["1e5 0 960", "0 1e5 540", "0 0 1"], "0.5 2.5"),
        (["2 0 0 1", "0 2 0 1", "0 0 2 1", "0 0 0 1"], None, "0.5 0.001 64"),
    ],
)
def test_cameras_that_project_are_accepted(tmp_path, extrinsic_rows, intrinsic_rows, depth_line):
    lines = _lines(DTU_TRAIN)
    if extrinsic_rows:
        lines[1:5] = extrinsic_rows
    if intrinsic_rows:
        lines[7:10] = intrinsic_rows
    lines[11] = depth_line
    path = tmp_path / "cam.txt"
    path.write_text("\n".join(lines))
    assert read_cam_txt(path).depth == tuple(float(v) for v in depth_line.split())


@pytest.mark.parametrize(
    "extrinsic,intrinsic,depth,message",
    [
        (np.eye(3), np.eye(3), (1, 2), "extrinsic: expected"),
        (np.eye(4), np.eye(4), (1, 2), "intrinsic: expected"),
        (np.eye(4)[None], np.eye(3), (1, 2), "extrinsic: expected"),
        (np.full((4, 4), np.nan), np.eye(3), (1, 2), "extrinsic: expected finite"),
        (np.eye(4), np.eye(3), (1,), "depth_values: expected 2 to 4"),
        (np.eye(4), np.eye(3), (1, 2, 3, 4, 5), "depth_values: expected 2 to 4"),
        (np.eye(4), np.eye(3), (1, float("inf")), "depth_values: expected finite"),
        (np.eye(4), np.eye(3), (1, 2, 3.5), "depth_values: expected depth_num"),
        (np.eye(4), np.diag([0.0, 1.0, 1.0]), (1, 2), r"intrinsic: expected an invertible intrinsic K"),
        (np.diag([1.0, 1.0, 1.0, 0.0]), np.eye(3), (1, 2), r"extrinsic: expected the last row .* 0 0 0 1"),
        (np.diag([1.0, 0.0, 1.0, 1.0]), np.eye(3), (1, 2), r"extrinsic: expected an invertible rotation block"),
        (np.eye(4), np.eye(3), (0, 2), r"depth_values: expected a positive depth_min"),
        (np.eye(4), np.eye(3), (2, 1, 8, 1.5), r"depth_values: expected depth_max \(4th number\) above depth_min"),
    ],
)
def test_write_rejects(tmp_path, extrinsic, intrinsic, depth, message):
    path = tmp_path / "cam.txt"
    with pytest.raises(ValueError, match=message):
        write_cam_txt(path, extrinsic, intrinsic, depth)
    assert not path.exists()
