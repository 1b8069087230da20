"""BOP pose CSV: rows round-trip, the header and fields are checked, writes are atomic."""

import numpy as np
import pytest

from cnos_runtime.errors import CnosError
from cnos_runtime.pose_results import HEADER, PoseRow, read_pose_results, write_pose_results


def rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_rows_round_trip(tmp_path):
    rows = [PoseRow(1, 3, 5, 0.75, rotation(0), np.array([10.5, -20.25, 800.0]), 0.5),
            PoseRow(2, 4, 6, 0.125, rotation(1), np.array([1.0, 2.0, 3.0]), -1.0)]
    path = write_pose_results(tmp_path / "m_d-test.csv", rows)
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER and len(lines) == 3
    fields = lines[1].split(",")
    assert len(fields) == 7 and len(fields[4].split()) == 9 and len(fields[5].split()) == 3
    back = read_pose_results(path)
    for row, read in zip(rows, back, strict=True):
        assert (read.scene_id, read.im_id, read.obj_id) == (row.scene_id, row.im_id, row.obj_id)
        assert read.score == pytest.approx(row.score) and read.time == pytest.approx(row.time)
        np.testing.assert_allclose(read.R, row.R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(read.t, row.t, rtol=0, atol=1e-9)


def test_row_major_rotation(tmp_path):
    R = np.arange(9, dtype=float).reshape(3, 3)
    path = write_pose_results(tmp_path / "r.csv", [PoseRow(1, 1, 1, 1.0, R, np.zeros(3))])
    assert path.read_text().splitlines()[1].split(",")[4].split() == [repr(float(v)) for v in range(9)]


@pytest.mark.parametrize("text, problem", [
    ("scene_id,im_id,obj_id,score\n", "not a BOP pose results CSV"),
    ("", "not a BOP pose results CSV"),
    (HEADER + "\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 0\n", "expected 7"),
    (HEADER + "\n1,2,x,0.5,1 0 0 0 1 0 0 0 1,0 0 0,1\n", "integers"),
    (HEADER + "\n1,2,3,0.5,1 0 0 0 1 0 0 0,0 0 0,1\n", "R must be 9"),
    (HEADER + "\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 nan,1\n", "t must be 3"),
    (HEADER + "\n1,2,3,high,1 0 0 0 1 0 0 0 1,0 0 0,1\n", "score"),
])
def test_bad_csv_is_one_line_error_naming_the_file(tmp_path, text, problem):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(CnosError, match=problem) as caught:
        read_pose_results(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(CnosError, match="file not found"):
        read_pose_results(tmp_path / "none.csv")
    (tmp_path / "b.csv").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(CnosError, match="not UTF-8"):
        read_pose_results(tmp_path / "b.csv")


def test_bad_row_writes_nothing(tmp_path):
    path = tmp_path / "out.csv"
    path.write_text("previous")
    with pytest.raises(CnosError, match="3x3"):
        write_pose_results(path, [PoseRow(1, 1, 1, 1.0, np.eye(2), np.zeros(3))])
    assert path.read_text() == "previous" and len(list(tmp_path.iterdir())) == 1
