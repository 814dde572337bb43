"""A damaged dataset store is refused with one line naming what is wrong; crashed records are
retried on resume; a negative root seed is refused up front (issue "Hardening", the store)."""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from trajdiffuser.cli import main
from trajdiffuser.dataset import GenerateConfig, StoreError, TrajectoryStore, generate
from trajdiffuser.dataset.records import STATUS_CODES, solve_task
from trajdiffuser.errors import UserError

from conftest import SMALL_N as N, SMALL_SEED as SEED

ARRAYS = ("index", "problem", "status", "iterations", "t_f", "wall_s", "z", "start")


def _config(out, **kw) -> GenerateConfig:
    return GenerateConfig(n=kw.pop("n", N), seed=kw.pop("seed", SEED), out=out, **{"workers": 2, **kw})


def _copy(store: TrajectoryStore, tmp_path: Path, legacy: bool = False) -> Path:
    out = tmp_path / "data"
    shutil.copytree(store.path, out)
    if legacy:
        _as_legacy(out)
    return out


def _as_legacy(path: Path) -> None:
    """Rewrite every array as the stores of earlier versions were written: zstd without a
    checksum, and chunks of nothing but fill values not written (zarr's default)."""
    import zarr

    group = zarr.open_group(str(path), mode="r+")
    for name in ARRAYS:
        old = group[name]
        data, fill = old[:], old.fill_value
        group.create_array(name, shape=old.shape, chunks=old.chunks, dtype=old.dtype, fill_value=fill,
                           overwrite=True, config={"write_empty_chunks": False})[:] = data
        assert "crc32c" not in (path / name / "zarr.json").read_text()


def _chunk(out: Path, name: str) -> Path:
    return out / name / "c" / "/".join(["0"] * {"z": 3, "problem": 2}.get(name, 1))


def _snapshot(out: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("trajdiffuser: error: "), err
    return err


# --- the chunks a store claims ------------------------------------------------------------

def test_every_chunk_is_checksummed_and_written(small_store):
    for name in ARRAYS:
        assert '"crc32c"' in (small_store.path / name / "zarr.json").read_text(), name
        assert _chunk(small_store.path, name).is_file(), name  # `start` is all 0 (cold), still written


def test_deleted_trajectory_chunk_is_refused_by_info_and_train(small_store, tmp_path, capsys):
    out = _copy(small_store, tmp_path)
    _chunk(out, "z").unlink()
    with pytest.raises(StoreError, match=r"array 'z' lacks chunk c/0/0/0 \(records 0-9 of 10 committed\)"):
        TrajectoryStore.open(out)
    assert main(["data", "info", str(out)]) == 2
    assert "array 'z' lacks chunk c/0/0/0" in _one_line_error(capsys)
    assert main(["train", "--data", str(out), "--out", str(tmp_path / "model"), "--steps", "1"]) == 2
    assert "array 'z' lacks chunk" in _one_line_error(capsys)
    assert not (tmp_path / "model" / "model.safetensors").exists()


def test_deleted_index_chunk_refuses_resume_and_writes_nothing(small_store, tmp_path, capsys):
    out = _copy(small_store, tmp_path)
    _chunk(out, "index").unlink()
    before = _snapshot(out)
    with pytest.raises(StoreError, match=r"array 'index' lacks chunk c/0 \(records 0-9"):
        generate(_config(out, n=N + 2))
    assert main(["generate", "--n", str(N), "--seed", str(SEED), "--out", str(out)]) == 2
    assert "array 'index' lacks chunk c/0" in _one_line_error(capsys)
    assert _snapshot(out) == before  # nothing re-solved, nothing appended


def test_flipped_bit_is_refused_on_read(small_store, tmp_path, capsys):
    out = _copy(small_store, tmp_path)
    chunk = _chunk(out, "z")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    store = TrajectoryStore.open(out)  # open decodes index and status only
    assert store.read(fields=["index", "t_f"])["index"].size == small_store.info()["n_converged"]
    with pytest.raises(StoreError, match=r"array 'z' chunk c/0/0/0 \(records 0-9 of 10 committed\) fails its checksum"):
        store.read()
    assert main(["data", "info", str(out)]) == 2  # the fingerprint reads every record
    assert "array 'z' chunk c/0/0/0" in _one_line_error(capsys)


def test_flipped_bit_in_index_is_refused_on_open(small_store, tmp_path):
    out = _copy(small_store, tmp_path)
    chunk = _chunk(out, "index")
    data = bytearray(chunk.read_bytes())
    data[0] ^= 0x01
    chunk.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="array 'index' chunk c/0 .* fails its checksum"):
        TrajectoryStore.open(out)


@pytest.mark.parametrize("legacy", [False, True], ids=["checksummed", "legacy"])
@pytest.mark.parametrize("name", ["z", "status"])
def test_garbled_chunk_is_a_user_error_not_a_codec_traceback(small_store, tmp_path, legacy, name):
    out = _copy(small_store, tmp_path, legacy=legacy)
    _chunk(out, name).write_bytes(np.random.default_rng(0).bytes(200))
    why = "cannot be decoded" if legacy else "fails its checksum"  # legacy: zstd's own error, wrapped
    with pytest.raises(StoreError, match=rf"array '{name}' chunk c/0[/0]* \(records 0-9 of 10 committed\) {why}") as exc:
        TrajectoryStore.open(out).read()
    assert "\n" not in str(exc.value)


def test_damaged_chunk_met_by_a_resume_is_named(small_store, tmp_path):
    """A resume updates the partly filled last chunk of every array: a damaged one is named."""
    out = _copy(small_store, tmp_path)
    _chunk(out, "t_f").write_bytes(b"\x00" * 40)
    with pytest.raises(StoreError, match=r"array 't_f' chunk c/0 .* fails its checksum"):
        generate(_config(out, n=N + 1, workers=1))


@pytest.mark.parametrize("damage,says", [
    ("duplicate", r"array 'index' holds index 0 twice \(records \d and \d; 1 duplicates\)"),
    ("out_of_range", r"array 'index' holds 99 at record 3, outside \[0, 10\)"),
    ("negative", r"array 'index' holds -1 at record 3, outside \[0, 10\)"),
    ("status", r"array 'status' holds unknown code 9 at record 3"),
])
def test_inconsistent_index_or_status_is_refused(small_store, tmp_path, damage, says):
    import zarr

    out = _copy(small_store, tmp_path)
    name = "status" if damage == "status" else "index"
    arr = zarr.open_array(str(out / name), mode="r+")
    if damage == "duplicate":
        row = int(np.flatnonzero(arr[:] == 0)[0])
        arr[(row + 1) % N] = 0
    else:
        arr[3] = {"out_of_range": 99, "negative": -1, "status": 9}[damage]
    with pytest.raises(StoreError, match=says):
        TrajectoryStore.open(out)


# --- stores of earlier versions (no checksums, fill-value chunks not written) ---------------

def test_a_legacy_store_opens_reads_and_resumes(small_store, tmp_path):
    out = _copy(small_store, tmp_path, legacy=True)
    assert not _chunk(out, "start").exists()  # all cold: zarr left it unwritten
    old = TrajectoryStore.open(out)
    assert old.fingerprint() == small_store.fingerprint()
    assert old.info()["complete"]
    generate(_config(out, n=N + 1, workers=1))
    resumed = TrajectoryStore.open(out)
    assert resumed.info()["n_total"] == N + 1 and resumed.info()["duplicate_indices"] == 0


@pytest.mark.parametrize("name", ["z", "index", "problem"])
def test_a_legacy_store_missing_a_chunk_it_must_hold_is_refused(small_store, tmp_path, name):
    out = _copy(small_store, tmp_path, legacy=True)
    _chunk(out, name).unlink()  # the store has converged records: their z chunk must exist
    with pytest.raises(StoreError, match=rf"array '{name}' lacks chunk c/0"):
        TrajectoryStore.open(out)


# --- crashed records are retried on resume ---------------------------------------------------

CRASH_INDEX = 4


def _sigkill_on_one_index(task):
    """Task function for the workers: the worker solving CRASH_INDEX is killed by a signal."""
    if task.index == CRASH_INDEX:
        os.kill(os.getpid(), signal.SIGKILL)
    return solve_task(task)


@pytest.mark.slow
def test_a_crashed_record_is_retried_on_resume_in_place(small_store, tmp_path, capsys):
    out = tmp_path / "data"
    first = generate(_config(out), task_fn=_sigkill_on_one_index)
    assert first.counts["crashed"] == 1
    store = TrajectoryStore.open(out)
    assert store.info()["status_counts"]["crashed"] == 1 and not store.info()["complete"]
    assert store.fingerprint() != small_store.fingerprint()
    row = int(np.flatnonzero(store._group["index"][:N] == CRASH_INDEX)[0])

    second = generate(_config(out, workers=1))
    assert second.n_skipped == N - 1 and second.n_solved == 1 and second.counts["crashed"] == 0
    store = TrajectoryStore.open(out)
    assert store.n_committed == N and store.info()["duplicate_indices"] == 0  # overwritten, not appended
    assert int(store._group["index"][row]) == CRASH_INDEX
    assert store.info()["complete"]
    assert store.fingerprint() == small_store.fingerprint()
    assert generate(_config(out)).n_solved == 0  # nothing left to do


def test_a_crashed_record_in_a_finished_store_is_retried(small_store, tmp_path):
    import zarr

    out = _copy(small_store, tmp_path)
    status = zarr.open_array(str(out / "status"), mode="r+")
    row = int(np.flatnonzero(status[:] == STATUS_CODES["converged"])[0])
    z = zarr.open_array(str(out / "z"), mode="r+")
    status[row], z[row] = STATUS_CODES["crashed"], np.nan
    assert TrajectoryStore.open(out).fingerprint() != small_store.fingerprint()
    summary = generate(_config(out, workers=1))
    assert summary.n_solved == 1 and summary.counts["converged"] == 1
    assert TrajectoryStore.open(out).fingerprint() == small_store.fingerprint()


# --- the root seed ---------------------------------------------------------------------------

def test_a_negative_seed_is_refused_up_front(tmp_path, capsys):
    out = tmp_path / "data"
    assert main(["generate", "--n", "2", "--seed", "-1", "--out", str(out), "--workers", "1"]) == 2
    err = _one_line_error(capsys)
    assert "--seed" in err and "-1" in err and "must be an integer >= 0" in err  # refused by the CLI's parser
    assert not out.exists()
    assert main(["problem", "--seed", "-1"]) == 2
    assert "--seed" in _one_line_error(capsys)
    with pytest.raises(UserError, match=r"seed -1: a root seed .*must be an integer >= 0"):
        GenerateConfig(n=2, seed=-1, out=out)
    from trajdiffuser.problem import sample_problem

    with pytest.raises(UserError, match="must be an integer >= 0"):
        sample_problem(-5, 0)
    assert sample_problem(np.int64(3), 0) == sample_problem(3, 0)
