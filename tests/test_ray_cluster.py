"""`generate --executor ray` on a real Ray cluster (`ray start --head`), joined the two standard
ways: RAY_ADDRESS set (what `ray job submit` does) and auto-detected (no address at all); and a
cluster address that does not answer, refused in seconds with one line (exit 2).

The head runs in a temp dir of its own (RAY_TMPDIR), so its address file is not the machine's
default one and no other Ray user on this machine finds it; it is stopped by killing its own
process group (not `ray stop`, which stops every Ray instance of the machine)."""

from __future__ import annotations

import importlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from trajdiffuser.cli import main
from trajdiffuser.dataset import TrajectoryStore

from conftest import SMALL_SEED as SEED

ray = pytest.importorskip("ray")
generate_module = importlib.import_module("trajdiffuser.dataset.generate")  # the package re-exports generate()

pytestmark = pytest.mark.slow

HEAD_CPUS = 3  # not the CLI's default of 2 workers, so a concurrency of 3 can only be the cluster's
N = 5
RAY = str(Path(sys.executable).with_name("ray"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def head():
    """A head node of HEAD_CPUS CPUs; yields (address, its RAY_TMPDIR)."""
    # short: Ray's unix sockets live under it (path limit ~107 characters)
    tmp = tempfile.mkdtemp(prefix="tdray", dir="/tmp")
    env = {**os.environ, "RAY_TMPDIR": tmp}
    env.pop("RAY_ADDRESS", None)
    # recent Ray requires a token for `ray start`; this is the one drivers here load too
    subprocess.run([RAY, "get-auth-token", "--generate"], env=env, check=True, capture_output=True, timeout=60)
    port = _free_port()
    proc = subprocess.Popen([RAY, "start", "--head", "--num-cpus", str(HEAD_CPUS), "--port", str(port),
                             "--include-dashboard=false", "--disable-usage-stats", "--block"],
                            env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        address_file = Path(tmp, "ray", "ray_current_cluster")
        deadline = time.monotonic() + 120
        while not address_file.exists():
            assert proc.poll() is None, "ray start --head exited"
            assert time.monotonic() < deadline, "ray start --head did not come up in 120 s"
            time.sleep(0.5)
        yield address_file.read_text().strip(), tmp
    finally:
        ray.shutdown()
        _stop_group(proc)
        shutil.rmtree(tmp, ignore_errors=True)


def _stop_group(proc: subprocess.Popen) -> None:
    """The head and everything it started share the process group this test made: SIGTERM
    (the head drains, then stops its processes), then SIGKILL whatever of the group is left."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> TrajectoryStore:
    out = tmp_path_factory.mktemp("local") / "data"
    assert main(["generate", "--n", str(N), "--seed", str(SEED), "--out", str(out)]) == 0
    return TrajectoryStore.open(out)


@pytest.fixture
def executors(monkeypatch):
    """The executors generate() makes, to read the concurrency they used; Ray not initialized
    before (an earlier test's private instance would be reused) nor left so after."""
    ray.shutdown()
    made = []
    real = generate_module.make_executor

    def spy(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(generate_module, "make_executor", spy)
    yield made
    ray.shutdown()


def _generate_on_ray(out: Path) -> int:
    # a generous per-problem limit: a new Ray worker's first task (imports, compile) may be slow here
    return main(["generate", "--n", str(N), "--seed", str(SEED), "--out", str(out), "--executor", "ray",
                 "--time-limit", "300"])


def _check_same_store(out: Path, reference: TrajectoryStore) -> None:
    info, ref = TrajectoryStore.open(out).info(), reference.info()
    assert info["n_total"] == N and info["complete"] and info["duplicate_indices"] == 0
    assert info["fingerprint"] == ref["fingerprint"]


def _check_ran_on_the_head(executors, address: str) -> None:
    assert len(executors) == 1 and executors[0].name == "ray"
    assert ray.get_runtime_context().gcs_address == address  # the head, not a private instance
    assert ray.cluster_resources()["CPU"] == HEAD_CPUS
    assert executors[0].workers is None and executors[0].in_flight == HEAD_CPUS


def test_generate_joins_the_cluster_at_ray_address(head, reference, executors, tmp_path, monkeypatch):
    address, _ = head
    monkeypatch.setenv("RAY_ADDRESS", address)  # as `ray job submit` runs the driver
    assert _generate_on_ray(tmp_path / "data") == 0
    _check_ran_on_the_head(executors, address)
    _check_same_store(tmp_path / "data", reference)


def test_generate_finds_the_cluster_ray_start_started(head, reference, executors, tmp_path, monkeypatch):
    address, ray_tmpdir = head
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", ray_tmpdir)  # where this head's `ray start` left its address file
    assert _generate_on_ray(tmp_path / "data") == 0
    _check_ran_on_the_head(executors, address)
    _check_same_store(tmp_path / "data", reference)


def test_an_address_that_does_not_answer_is_refused_fast(tmp_path, capsys, monkeypatch):
    from trajdiffuser.dataset.executors import RayExecutor

    monkeypatch.setattr(RayExecutor, "connect_timeout_s", 3.0)
    t0 = time.monotonic()
    code = main(["generate", "--n", "2", "--seed", str(SEED), "--out", str(tmp_path / "data"),
                 "--executor", "ray", "--ray-address", "127.0.0.1:1"])
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "127.0.0.1:1" in err and "ray start --head" in err, err
    assert elapsed < 30, f"took {elapsed:.0f} s"
    assert not ray.is_initialized()
    ray.shutdown()
