"""Files of every kind (demonstrations, cost datasets, rollouts, teachers): a damaged or foreign
file is refused with a message that names it, and a failed write leaves the old file as it was."""

from __future__ import annotations

import json
import resource
import signal
import struct
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from iil_studio.cli import main
from iil_studio.demonstrations import DemonstrationError, Demonstrations, load_demonstrations, save_demonstrations
from iil_studio.discovery.dataset import CostDataset, DatasetError, load_dataset
from iil_studio.rollouts import Rollout, RolloutError, load_rollout
from iil_studio.symbolic.tree import InputSpace

RNG = np.random.default_rng(0)
N = 200


def _demos() -> Demonstrations:
    return Demonstrations(obs=RNG.normal(size=(N, 4)), act=RNG.normal(size=(N, 1)), next_obs=RNG.normal(size=(N, 4)),
                          done=np.zeros(N, bool), terminated=np.zeros(N, bool), rewards=np.ones(N),
                          metadata={"env_id": "InvertedPendulum-v5"})


def _rollout(t: int = 50) -> Rollout:
    return Rollout("InvertedPendulum-v5", RNG.normal(size=(t + 1, 2)), RNG.normal(size=(t + 1, 2)),
                   RNG.normal(size=(t, 5)), np.ones(t), np.ones(t), np.zeros(t, np.int64))


def _damage_deflate(path: Path, member: str) -> Path:
    """Make ``member``'s deflate stream invalid for zlib itself (a reserved block type in its
    first byte), which no CRC check catches first."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    assert info.compress_type == zipfile.ZIP_DEFLATED
    name_len, extra_len = struct.unpack_from("<HH", data, info.header_offset + 26)
    data[info.header_offset + 30 + name_len + extra_len] = 0b111  # BFINAL 1, BTYPE 11 (reserved)
    path.write_bytes(bytes(data))
    return path


def _good_files(folder: Path) -> dict[str, tuple]:
    cost = folder / "cost.npz"
    np.savez_compressed(cost, obs=RNG.normal(size=(N, 4)), act=RNG.normal(size=(N, 1)), cost=RNG.random(N))
    return {
        "demonstrations": (save_demonstrations(_demos(), folder / "demos.npz"), load_demonstrations, DemonstrationError),
        "dataset": (cost, load_dataset, DatasetError),
        "rollout": (_rollout().save(folder / "rollout.npz"), load_rollout, RolloutError),
    }


@pytest.mark.parametrize("kind", ["demonstrations", "dataset", "rollout"])
def test_a_damaged_compressed_stream_is_refused_naming_the_file(tmp_path, kind):
    path, load, error = _good_files(tmp_path)[kind]
    _damage_deflate(path, "X.npy" if kind == "rollout" else "obs.npy")
    with pytest.raises(error, match=f"{path}: not a readable .npz.*decompressing"):
        load(path)


def test_score_of_a_damaged_dataset_exits_2(tmp_path, capsys):
    path = _damage_deflate(_good_files(tmp_path)["dataset"][0], "obs.npy")
    assert main(["score", "--expr", "s0", str(path)]) == 2
    assert f"{path}: not a readable .npz" in capsys.readouterr().err


def _rollout_file(path: Path, meta_over: dict | None = None, drop: str | None = None, **arrays) -> Path:
    _rollout().save(path)
    with np.load(path) as z:
        content = {k: z[k] for k in z.files}
    meta = json.loads(content["meta"].tobytes().decode()) | (meta_over or {})
    meta.pop(drop, None)
    content["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(path, **(content | arrays))
    return path


def test_foreign_and_damaged_rollouts_are_rollout_errors(tmp_path):
    notes = tmp_path / "notes.npz"
    notes.write_bytes(b"episode notes, not an archive\n" * 4)
    np.save(tmp_path / "arr.npy", np.zeros(3))
    array = (tmp_path / "arr.npy").replace(tmp_path / "arr.npz")
    cases = [
        (notes, "not a zip archive"),
        (array, "not a zip archive"),
        (tmp_path, "is a folder"),
        (tmp_path / "none.npz", "no such file"),
        (_rollout_file(tmp_path / "nostep.npz", drop="step"), "metadata 'step' is missing"),
        (_rollout_file(tmp_path / "env.npz", {"env_id": 3}), "metadata 'env_id' is not a str"),
        (_rollout_file(tmp_path / "meta.npz", {"metadata": [1]}), "'metadata' is not a JSON object"),
        (_rollout_file(tmp_path / "strX.npz", X=np.array([["a"] * 5] * 50)), "X must hold real numbers"),
    ]
    for path, message in cases:
        with pytest.raises(RolloutError, match=f"rollout file {path}: .*{message}"):
            load_rollout(path)
    assert load_rollout(_rollout_file(tmp_path / "good.npz")).length == 50


@contextmanager
def _disk_full_after(nbytes: int):
    """Files this process writes stop growing at ``nbytes`` (EFBIG), as on a full disk."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old_handler)


def _bigger_demos() -> Demonstrations:
    n = 20_000
    return Demonstrations(obs=RNG.normal(size=(n, 4)), act=RNG.normal(size=(n, 1)), next_obs=RNG.normal(size=(n, 4)),
                          done=np.zeros(n, bool), terminated=np.zeros(n, bool), rewards=RNG.normal(size=n),
                          metadata={"env_id": "InvertedPendulum-v5"})


def test_a_failed_write_keeps_the_previous_demonstrations(tmp_path):
    path = save_demonstrations(_demos(), tmp_path / "d.npz")
    before = path.read_bytes()
    with _disk_full_after(len(before) + 1000), pytest.raises(DemonstrationError, match=f"{path}: cannot be written"):
        save_demonstrations(_bigger_demos(), path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["d.npz"]
    assert load_demonstrations(path).n == N


def test_a_failed_write_keeps_the_previous_cost_dataset(tmp_path):
    path = tmp_path / "c.npz"
    CostDataset(RNG.normal(size=(N, 2)), RNG.normal(size=N), InputSpace(("a", "b"))).save_npz(path)
    before = path.read_bytes()
    big = CostDataset(RNG.normal(size=(50_000, 2)), RNG.normal(size=50_000), InputSpace(("a", "b")))
    with _disk_full_after(len(before) + 1000), pytest.raises(DatasetError, match=f"{path}: cannot be written"):
        big.save_npz(path)
    assert path.read_bytes() == before and load_dataset(path).n == N


def test_a_failed_write_keeps_the_previous_teacher(tmp_path):
    from iil_studio.demonstrations import bundled_teacher
    from iil_studio.demonstrations.teacher import load_teacher, teacher_files

    teacher = load_teacher(bundled_teacher("Hopper-v5"), "Hopper-v5")
    zip_path, pkl_path = teacher_files(tmp_path, "Hopper-v5")
    zip_path.write_bytes(b"old zip")
    pkl_path.write_bytes(b"old statistics")
    with _disk_full_after(10_000), pytest.raises(DemonstrationError, match=f"{zip_path}: cannot be written"):
        teacher.save(tmp_path)
    assert zip_path.read_bytes() == b"old zip" and pkl_path.read_bytes() == b"old statistics"
    assert teacher.save(tmp_path) == [zip_path, pkl_path]
    again = load_teacher(zip_path, "Hopper-v5")
    obs = np.linspace(-1, 1, 11)
    np.testing.assert_array_equal(again.act(obs), teacher.act(obs))
