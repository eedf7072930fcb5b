"""Loading (s, a, c) data: good files load, bad ones name their problem."""

from __future__ import annotations

import numpy as np
import pytest

from iil_studio.discovery.dataset import CostDataset, DatasetError, load_dataset
from iil_studio.symbolic.tree import InputSpace


def test_npz_obs_act_cost(tmp_path):
    obs, act = np.random.rand(20, 3), np.random.rand(20, 2)
    np.savez(tmp_path / "d.npz", obs=obs, act=act, cost=obs[:, 0])
    ds = load_dataset(tmp_path / "d.npz")
    assert ds.X.shape == (20, 5) and ds.inputs.names == ("s0", "s1", "s2", "s3", "s4")
    np.testing.assert_array_equal(ds.X[:, 3:], act)


def test_npz_xy_with_names_round_trip(tmp_path):
    ds = CostDataset(np.random.rand(10, 2), np.random.rand(10), InputSpace(("height", "speed")))
    ds.save_npz(tmp_path / "d.npz")
    back = load_dataset(tmp_path / "d.npz")
    assert back.inputs.names == ("height", "speed")
    np.testing.assert_array_equal(back.cost, ds.cost)


def test_csv_header_names(tmp_path):
    (tmp_path / "d.csv").write_text("height,speed,cost\n1,2,3\n4,5,6\n")
    ds = load_dataset(tmp_path / "d.csv")
    assert ds.inputs.names == ("height", "speed")
    assert ds.cost.tolist() == [3.0, 6.0]


@pytest.mark.parametrize(
    "content, match",
    [
        ("", "empty"),
        ("a,b,cost\n", "no rows"),
        ("a,b,cost\n1,2\n", "line 2 has 2 fields"),
        ("a,b,cost\n1,x,3\n", "'x' is not a number"),
        ("a,b,cost\n1,nan,3\n", "NaN or inf"),
        ("a,b,cost\n1,2,inf\n", "cost value"),
        ("cost\n1\n", "at least one input column"),
        ("a,a,cost\n1,2,3\n", "used twice"),
        ("add,b,cost\n1,2,3\n", "reserved"),
    ],
)
def test_bad_csv(tmp_path, content, match):
    (tmp_path / "d.csv").write_text(content)
    with pytest.raises(DatasetError, match=match):
        load_dataset(tmp_path / "d.csv")


def test_csv_with_a_byte_order_mark_loads_like_without(tmp_path):
    (tmp_path / "excel.csv").write_bytes(b"\xef\xbb\xbfheight,speed,cost\n1,2,3\n")
    ds = load_dataset(tmp_path / "excel.csv")
    assert ds.inputs.names == ("height", "speed") and ds.X.tolist() == [[1.0, 2.0]]


@pytest.mark.parametrize("content", [
    'height,speed,cost\n"1,2,3\n' + "1,2,3\n" * 30_000,  # a stray quote runs to the end of the file
    "a,b,cost\n1,1," + "9" * 200_000 + "\n",
])
def test_csv_the_csv_module_cannot_read_is_refused(tmp_path, content):
    (tmp_path / "d.csv").write_text(content)
    with pytest.raises(DatasetError, match=f"{tmp_path / 'd.csv'}: not a readable CSV .*field limit.*stopped at line"):
        load_dataset(tmp_path / "d.csv")


def test_bad_npz_and_paths(tmp_path):
    with pytest.raises(DatasetError, match="no such file"):
        load_dataset(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="not a readable .npz"):
        load_dataset(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", foo=np.zeros(3))
    with pytest.raises(DatasetError, match="expected arrays"):
        load_dataset(tmp_path / "other.npz")
    np.savez(tmp_path / "shape.npz", X=np.zeros((4, 2)), y=np.zeros(5))
    with pytest.raises(DatasetError, match="4 input rows but 5 cost values"):
        load_dataset(tmp_path / "shape.npz")
    np.savez(tmp_path / "flat.npz", X=np.zeros(4), y=np.zeros(4))
    with pytest.raises(DatasetError, match="2-D"):
        load_dataset(tmp_path / "flat.npz")
    np.savez(tmp_path / "empty.npz", X=np.zeros((0, 2)), y=np.zeros(0))
    with pytest.raises(DatasetError, match="empty"):
        load_dataset(tmp_path / "empty.npz")
    (tmp_path / "d.txt").write_text("1")
    with pytest.raises(DatasetError, match="unknown data format"):
        load_dataset(tmp_path / "d.txt")
    with pytest.raises(DatasetError, match="is a folder"):
        load_dataset(tmp_path)
