"""Generic pose files: CSV (x,y,yaw_deg[,city][,sample_id]) and .npy (N, 3)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import NUSCENES_ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sdprior.errors import InputFileError, PoseError, SdpriorError
from sdprior.poses.check import MAX_ABS_YAW_DEG, as_poses, as_sample_indices, yaw_error
from sdprior.poses.generic import read_pose_file
from sdprior.poses.poseset import PoseSet, as_pose_set

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


def write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_csv_with_cities_and_ids(tmp_path):
    path = write(tmp_path, "p.csv", "sample_id,x,y,yaw_deg,city,note\na,1.5,-2,90,boston-seaport,x\nb,3,4,-45.25,,y\n")
    poses = read_pose_file(path)
    np.testing.assert_array_equal(poses.poses, [[1.5, -2.0, 90.0], [3.0, 4.0, -45.25]])
    assert poses.poses.dtype == np.float64
    assert poses.cities == ["boston-seaport", None]
    assert poses.sample_ids == ["a", "b"]


def test_csv_minimal_with_bom_spaces_and_blank_lines(tmp_path):
    path = write(tmp_path, "p.CSV", "\ufeff X , Y ,Yaw_Deg\n 1 , 2 , 3 \n\n4,5,6\n")
    poses = read_pose_file(path)
    np.testing.assert_array_equal(poses.poses, [[1, 2, 3], [4, 5, 6]])
    assert poses.cities == [None, None] and poses.sample_ids == ["pose0", "pose1"]


def test_the_nuscenes_fixture_pose_list_reads():
    poses = read_pose_file(NUSCENES_ROOT / "fixture_poses.csv")
    assert len(poses) == 70 and poses.unique_cities() == ["boston-seaport"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty file"),
        ("x,y\n1,2\n", r"missing column\(s\) yaw_deg \(header: x,y\)"),
        ("x,y,yaw_deg\n", "no poses"),
        ("x,y,yaw_deg\n1,2,3\n1,two,3\n", "line 3: y is not a number \\('two'\\)"),
        ("x,y,yaw_deg\n1,2,3\n\n1,2,nan\n", "line 4: yaw_deg is not finite"),
        ("x,y,yaw_deg\n1,2,inf\n", "line 2: yaw_deg is not finite"),
        ("x,y,yaw_deg\n1,2\n", "line 2: missing value for yaw_deg"),
        ("x,y,yaw_deg,sample_id\n1,2,3,a\n4,5,6,a\n", "line 3: duplicate sample_id 'a' \\(first on line 2\\)"),
        ("x,y,yaw_deg,sample_id\n1,2,3,\n", "line 2: empty sample_id"),
    ],
)
def test_csv_errors_name_the_line(tmp_path, text, message):
    with pytest.raises(PoseError, match=message) as info:
        read_pose_file(write(tmp_path, "poses.csv", text))
    assert "\n" not in str(info.value) and str(info.value).startswith("poses.csv")


def test_npy(tmp_path):
    array = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.int32)
    np.save(tmp_path / "p.npy", array)
    poses = read_pose_file(tmp_path / "p.npy")
    assert poses.poses.dtype == np.float64
    np.testing.assert_array_equal(poses.poses, array)
    assert poses.cities == [None, None] and poses.sample_ids == ["pose0", "pose1"]


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((4, 2)), r"expected shape \(N, 3\) .*got \(4, 2\)"),
        (np.zeros(3), r"got \(3,\)"),
        (np.zeros((0, 3)), r"got \(0, 3\)"),
        (
            np.array([[1, 2, 3], [4, np.nan, 6], [np.inf, 0, 0]]),
            r"row 1 is not finite: \[4.0, nan, 6.0\] \(and 1 more\)",
        ),
        (np.array([["a", "b", "c"]]), "float or integer array; got dtype <U1"),
        (np.array([[1, 2, None]], dtype=object), "not a numeric .npy array"),
    ],
)
def test_npy_errors(tmp_path, array, message):
    np.save(tmp_path / "p.npy", array, allow_pickle=True)
    with pytest.raises(PoseError, match=message):
        read_pose_file(tmp_path / "p.npy")


def test_file_type_and_presence(tmp_path):
    with pytest.raises(InputFileError, match="pose file not found"):
        read_pose_file(tmp_path / "nope.csv")
    with pytest.raises(PoseError, match="unknown type '.txt'"):
        read_pose_file(write(tmp_path, "p.txt", "x,y,yaw_deg\n1,2,3\n"))
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY\x01\x00garbage")
    with pytest.raises(PoseError, match="bad.npy"):
        read_pose_file(tmp_path / "bad.npy")
    (tmp_path / "latin.csv").write_bytes("x,y,yaw_deg,city\n1,2,3,Z\xfcrich\n".encode("latin-1"))
    with pytest.raises(PoseError, match="not a UTF-8 text file"):
        read_pose_file(tmp_path / "latin.csv")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(arrays(np.float64, st.tuples(st.integers(1, 20), st.just(3)), elements=finite))
def test_csv_and_npy_round_trip_exactly(tmp_path, array):
    np.save(tmp_path / "r.npy", array)
    np.testing.assert_array_equal(read_pose_file(tmp_path / "r.npy").poses, array)
    lines = ["x,y,yaw_deg"] + [",".join(repr(float(v)) for v in row) for row in array]
    np.testing.assert_array_equal(read_pose_file(write(tmp_path, "r.csv", "\n".join(lines) + "\n")).poses, array)


def test_pose_set_validation():
    assert as_pose_set([1, 2, 3]).poses.shape == (1, 3)
    with pytest.raises(PoseError, match="shape"):
        PoseSet(np.zeros((2, 4)))
    with pytest.raises(PoseError, match="row 1 is not finite"):
        PoseSet(np.array([[0, 0, 0], [0, np.nan, 0]]))
    with pytest.raises(SdpriorError, match="2 poses but 1 cities"):
        PoseSet(np.zeros((2, 3)), ["PIT"], ["a", "b"])
    both = PoseSet.concatenate([as_pose_set([1, 2, 3], ["PIT"], ["a"]), as_pose_set([[4, 5, 6]], None, ["b"])])
    assert both.cities == ["PIT", None] and both.sample_ids == ["a", "b"] and both.unique_cities() == ["PIT"]


def test_the_one_pose_check():
    assert as_poses([1, 2, 3]).shape == (1, 3) and as_poses(np.zeros((0, 3))).shape == (0, 3)
    assert as_poses(np.ones((2, 3), dtype=np.int32)).dtype == np.float64
    with pytest.raises(PoseError, match=r"poses must have shape \(N, 3\).*got shape \(2, 4\)"):
        as_poses(np.zeros((2, 4)))
    with pytest.raises(PoseError, match="poses must be numbers"):
        as_poses([["a", "b", "c"]])
    with pytest.raises(PoseError, match=r"^pose row 1 is not finite: \[0.0, inf, 0.0\]$"):
        as_poses([[0, 0, 0], [0, np.inf, 0]])
    with pytest.raises(PoseError, match=r"^p.npy: row 0 is not finite"):
        as_poses([[np.nan, 0, 0]], "p.npy")
    np.testing.assert_array_equal(as_sample_indices(None, 3), [0, 1, 2])
    with pytest.raises(PoseError, match="non-negative integers"):
        as_sample_indices([0, -1], 2)


def test_the_pose_check_bounds_the_yaw():
    """|yaw| <= MAX_ABS_YAW_DEG (1e6 degrees): larger ones are units slips; within it, yaws are kept as given."""
    assert MAX_ABS_YAW_DEG == 1e6
    kept = as_poses([[0, 0, 1e6], [0, 0, -1e6], [0, 0, 3600.25], [1e7, -1e7, 0]])
    np.testing.assert_array_equal(kept[:, 2], [1e6, -1e6, 3600.25, 0])
    with pytest.raises(PoseError, match=r"^pose row 1: yaw 1e\+300 degrees is out of range \(\|yaw\| <= 1,000,000; "):
        as_poses([[0, 0, 0], [0, 0, 1e300]])
    with pytest.raises(PoseError, match=r"^p.npy: row 0 \(and 1 more\): yaw -1000000.5 degrees is out of range"):
        as_poses([[0, 0, -1000000.5], [0, 0, 0], [0, 0, 2e6]], "p.npy")
    with pytest.raises(PoseError, match="yaw 1e\\+300"):
        PoseSet(np.array([[0.0, 0.0, 1e300]]))
    assert yaw_error(-1e6) is None and yaw_error(0.0) is None
    assert yaw_error(float("inf")) == "yaw inf is not finite" and yaw_error(float("nan")) == "yaw nan is not finite"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("x,y,yaw_deg\n1,2,3\n1,2,1e300\n", r"^poses.csv line 3: yaw 1e\+300 degrees is out of range"),
        ("x,y,yaw_deg\n1,2,-1000001\n", r"^poses.csv line 2: yaw -1000001.0 degrees is out of range"),
    ],
)
def test_csv_yaw_out_of_range_names_the_line(tmp_path, text, message):
    with pytest.raises(PoseError, match=message) as info:
        read_pose_file(write(tmp_path, "poses.csv", text))
    assert "\n" not in str(info.value)


def test_npy_yaw_out_of_range_names_the_row(tmp_path):
    np.save(tmp_path / "p.npy", np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 5e6]]))
    with pytest.raises(PoseError, match=r"^p.npy: row 1: yaw 5000000.0 degrees is out of range"):
        read_pose_file(tmp_path / "p.npy")
