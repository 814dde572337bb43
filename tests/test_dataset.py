"""Dataset generation and the store: resume after SIGKILL / Ctrl-C, Ray, refusals, failures."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from trajdiffuser.cli import main
from trajdiffuser.dataset import GenerateConfig, StoreError, TrajectoryStore, generate
from trajdiffuser.dataset.records import STATUS_CODES, problem_to_vector, solve_task
from trajdiffuser.problem import sample_problem
from trajdiffuser.warm_starts import WarmStarts

from conftest import SMALL_N as N, SMALL_SEED as SEED


def _config(out, **kw) -> GenerateConfig:
    return GenerateConfig(n=kw.pop("n", N), seed=kw.pop("seed", SEED), out=out, **{"workers": 2, **kw})


@pytest.fixture
def reference(small_store) -> TrajectoryStore:
    return small_store


def test_store_holds_every_record(reference):
    info = reference.info()
    assert info["n_total"] == N and info["complete"] and info["duplicate_indices"] == 0
    assert sum(info["status_counts"].values()) == N
    assert info["n_converged"] >= 1 and info["status_counts"]["infeasible"] >= 1  # seed 3 has both
    allrec = reference.read(status=None)
    assert allrec["index"].tolist() == list(range(N))
    for i, row in zip(allrec["index"], allrec["problem"]):
        np.testing.assert_array_equal(row, problem_to_vector(sample_problem(SEED, int(i))))


def _thrust_to_weight(p) -> float:
    return p.T_max / (p.m_wet * float(np.linalg.norm(p.g)))


def test_info_counts_convergence_by_thrust_to_weight(reference):
    """The rates recomputed from the sampler's own problems (T/W = T_max / (m_wet |g|))."""
    by_tw = reference.info()["converged_by_thrust_to_weight"]
    rec = reference.read(status=None, fields=["index", "status"])
    for key, bound in ((">=1", 1.0), (">=1.05", 1.05)):
        sel = [i for i in rec["index"] if _thrust_to_weight(sample_problem(SEED, int(i))) >= bound]
        conv = [i for i in sel if rec["status"][i] == STATUS_CODES["converged"]]
        assert by_tw[key]["n"] == len(sel) and by_tw[key]["n_converged"] == len(conv)
        assert by_tw[key]["rate"] == (pytest.approx(len(conv) / len(sel)) if sel else None)
        proven = [i for i in sel if sample_problem(SEED, int(i)).infeasibility_reason() is not None]
        assert by_tw[key]["n_proven_infeasible"] == len(proven)
        assert by_tw[key]["rate_excluding_proven_infeasible"] == pytest.approx(len(conv) / (len(sel) - len(proven)))
    assert by_tw[">=1"]["n"] < N  # seed 3 has problems with T/W < 1


def test_reader_filters_by_status(reference):
    conv = reference.read()  # converged by default
    assert len(conv["index"]) == reference.info()["n_converged"]
    assert np.all(conv["status"] == STATUS_CODES["converged"]) and np.all(np.isfinite(conv["z"]))
    infeasible = reference.read("infeasible")
    assert np.all(np.isnan(infeasible["z"])) and np.all(np.isnan(infeasible["t_f"]))
    both = reference.read(["converged", "infeasible"], fields=["index"])
    assert len(both["index"]) == len(conv["index"]) + len(infeasible["index"])
    with pytest.raises(Exception, match="unknown status 'done'"):
        reference.read("done")


def test_stored_trajectories_start_at_the_problem(reference):
    for problem, z in zip(reference.problems(), reference.read()["z"]):
        np.testing.assert_allclose(z[:14, 0], problem.x0, atol=1e-9)
        assert abs(z[0, -1]) < 1e-6  # lands at the origin


@pytest.mark.slow
def test_resume_after_sigkill_equals_uninterrupted(reference, tmp_path):
    out = tmp_path / "data"
    code = (f"from trajdiffuser.dataset import GenerateConfig, generate\n"
            f"generate(GenerateConfig(n={N}, seed={SEED}, out={str(out)!r}, workers=2, flush_every=1))\n")
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        _wait_for_commits(out, at_least=2, proc=proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    committed = TrajectoryStore.open(out).n_committed
    assert 2 <= committed < N, "the kill must land mid-run for this test to mean anything"
    summary = generate(_config(out))
    assert summary.n_skipped == committed and summary.n_solved == N - committed
    store = TrajectoryStore.open(out)
    assert store.info()["duplicate_indices"] == 0
    assert store.fingerprint() == reference.fingerprint()


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a non-interactive shell's `cmd &` leaves it


@pytest.mark.parametrize("sig,started_with_sigint_ignored", [
    (signal.SIGINT, False), (signal.SIGTERM, False),
    (signal.SIGINT, True),  # e.g. launched in the background from a script: `kill -INT` must still stop it
], ids=["sigint", "sigterm", "sigint-inherited-ignored"])
@pytest.mark.slow
def test_ctrl_c_or_sigterm_commits_then_resumes(reference, tmp_path, sig, started_with_sigint_ignored):
    out = tmp_path / "data"
    proc = subprocess.Popen([sys.executable, "-m", "trajdiffuser", "generate", "--n", str(N), "--seed", str(SEED),
                             "--out", str(out), "--workers", "1"], stderr=subprocess.PIPE, text=True,
                            preexec_fn=_ignore_sigint if started_with_sigint_ignored else None)
    err = _signal_after_first_solve(proc, sig)
    assert proc.returncode == 130, err
    assert "Run the same command to resume" in err
    assert main(["generate", "--n", str(N), "--seed", str(SEED), "--out", str(out)]) == 0
    assert TrajectoryStore.open(out).fingerprint() == reference.fingerprint()


@pytest.mark.slow
def test_ray_executor_writes_the_same_store(reference, warm_store, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "data"
    # a generous per-problem limit (not part of a record's identity): on a loaded machine the
    # first task of each new Ray worker (start-up, imports, subproblem compile) ran past 20 s
    # a private instance ("local"), whatever cluster the machine may run
    generate(_config(out, executor="ray", ray_address="local", time_limit_s=300.0))
    assert TrajectoryStore.open(out).fingerprint() == reference.fingerprint()
    # warm-started: the guesses travel in the tasks, so Ray workers need no model
    generate(_config(tmp_path / "warm", executor="ray", ray_address="local", time_limit_s=300.0),
             guesses=WarmStarts(""))
    assert TrajectoryStore.open(tmp_path / "warm").fingerprint() == warm_store.fingerprint()


def test_resume_with_other_arguments_is_refused(reference, tmp_path):
    with pytest.raises(StoreError, match="different root_seed"):
        generate(_config(reference.path, seed=SEED + 1))
    with pytest.raises(StoreError, match=r'different settings \(solver: store "clarabel", this run "ecos"\)'):
        generate(_config(reference.path, solver="ecos"))
    with pytest.raises(StoreError, match="different problem_template"):
        generate(_config(reference.path, stc_aoa=True))
    assert TrajectoryStore.open(reference.path).info()["n_total"] == N


def test_foreign_directory_is_refused_and_untouched(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert main(["generate", "--n", "3", "--seed", "0", "--out", str(out)]) == 2
    assert "not a trajdiffuser dataset store" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] and (out / "notes.txt").read_text() == "keep me"
    assert main(["data", "info", str(out)]) == 2


def test_foreign_zarr_group_is_refused(tmp_path, capsys):
    import zarr

    out = tmp_path / "other.zarr"
    zarr.open_group(str(out), mode="w").attrs["owner"] = "someone else"
    before = (out / "zarr.json").read_bytes()
    assert main(["generate", "--n", "3", "--seed", "0", "--out", str(out)]) == 2
    assert "without our metadata" in capsys.readouterr().err
    assert (out / "zarr.json").read_bytes() == before


@pytest.mark.parametrize("damage", ["garbage_metadata", "missing_array", "short_array"])
def test_corrupt_store_gets_a_clear_error(reference, tmp_path, capsys, damage):
    import shutil

    out = tmp_path / "data"
    shutil.copytree(reference.path, out)
    if damage == "garbage_metadata":
        (out / "zarr.json").write_text("{not json")
        expected = "corrupt store metadata"
    elif damage == "missing_array":
        shutil.rmtree(out / "z")
        expected = "array 'z' is missing"
    else:
        meta = json.loads((out / "t_f" / "zarr.json").read_text())
        meta["shape"] = [3]
        (out / "t_f" / "zarr.json").write_text(json.dumps(meta))
        expected = "array 't_f' holds 3 records"
    snapshot = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main(["generate", "--n", str(N), "--seed", str(SEED), "--out", str(out)]) == 2
    assert expected in capsys.readouterr().err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == snapshot  # nothing overwritten


# a task function for the workers: problem 1 kills its worker, problem 2 hangs
def _crash_or_hang(task):
    if task.index == 1:
        os._exit(3)
    if task.index == 2:
        time.sleep(3600)
    return solve_task(task)


@pytest.mark.slow
def test_crashed_and_hung_workers_become_failure_records(tmp_path):
    out = tmp_path / "data"
    summary = generate(_config(out, n=5, seed=0, hard_limit_s=8.0), task_fn=_crash_or_hang)
    assert summary.counts["crashed"] == 1 and summary.counts["time_limit"] == 1
    rec = TrajectoryStore.open(out).read(status=None)
    assert rec["index"].tolist() == [0, 1, 2, 3, 4]
    status = dict(zip(rec["index"].tolist(), rec["status"].tolist()))
    assert status[1] == STATUS_CODES["crashed"] and status[2] == STATUS_CODES["time_limit"]
    assert status[0] == STATUS_CODES["converged"]  # and the run went on around them


def test_soft_time_limit_is_recorded(tmp_path):
    out = tmp_path / "data"
    summary = generate(_config(out, n=3, seed=0, time_limit_s=1e-4, workers=1))
    assert summary.counts["time_limit"] >= 1
    assert len(TrajectoryStore.open(out).read()["index"]) == summary.counts["converged"]


def test_data_info_json_and_plot(reference, tmp_path, capsys):
    assert main(["data", "info", str(reference.path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_total"] == N and info["fingerprint"] == reference.fingerprint()
    assert info["distribution_changes"] == {}  # the paper's ranges
    assert set(info["status_counts"]) == set(STATUS_CODES)
    png = tmp_path / "panels.png"
    assert main(["data", "plot", str(reference.path), "--out", str(png), "--n", "50"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["data", "plot", str(reference.path), "--out", str(tmp_path / "no" / "x.png")]) == 2


def _signal_after_first_solve(proc: subprocess.Popen, sig: int) -> str:
    """Send `sig` as soon as the progress (one stderr line per finished problem when stderr is
    not a terminal) shows a finished problem, so that the signal lands mid-run however fast
    the machine (a fixed delay did not: a fast run had finished before it); returns stderr."""
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if re.search(rf" [1-9][0-9]*/{N},", line):
            proc.send_signal(sig)
            break
    _, rest = proc.communicate(timeout=60)
    return "".join(seen) + rest


def _wait_for_commits(out: Path, at_least: int, proc: subprocess.Popen, timeout: float = 90.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, "generator ended before it could be interrupted"
        try:
            if TrajectoryStore.open(out).n_committed >= at_least:
                return
        except StoreError:
            pass  # not created yet
        time.sleep(0.05)
    raise AssertionError("no commits within the timeout")


# --- generation warm-started by TrajDiffuser (warm_starts.py) ----------------------------

def test_a_model_without_a_student_warm_starts_as_land_draws(tmp_path):
    """The generation's warm start is land's draw (its few even DDIM steps, guided at every
    level), not the model's own default DDIM: a model without a distilled sampler."""
    import torch

    from trajdiffuser.dataset.records import Task
    from trajdiffuser.diffusion import TrajDiffuser
    from trajdiffuser.models import SHIPPED_DRAWN_MODEL
    from trajdiffuser.sampling_plan import LAND_STEPS, resolve_plan
    from trajdiffuser.warm_starts import draw_seed

    guesses = WarmStarts(SHIPPED_DRAWN_MODEL)
    assert guesses.plan.sampler == "ddim" and guesses.identity["steps"] == LAND_STEPS
    task = Task(root_seed=SEED, index=1, distribution={}, settings={}, stc_aoa=None, K=guesses.K)
    z, t_f = guesses.attach(task).warm_start
    model = TrajDiffuser.load(SHIPPED_DRAWN_MODEL)
    plan = resolve_plan(model, for_land=True)
    assert (plan.spacing, plan.guidance_below) == (1.0, model.schedule.T - 1)
    torch.set_num_threads(1)
    land_draw = model.sample(sample_problem(SEED, 1).replace(K=guesses.K), n=1, steps=LAND_STEPS,
                             seed=draw_seed(SEED, 1), spacing=1.0, guidance_below=model.schedule.T - 1)
    np.testing.assert_array_equal(z, land_draw.z[0])
    assert t_f == float(land_draw.t_f[0])
    own_default = model.sample(sample_problem(SEED, 1).replace(K=guesses.K), n=1, steps=LAND_STEPS,
                               seed=draw_seed(SEED, 1))
    assert not np.array_equal(z, own_default.z[0])


@pytest.fixture(scope="module")
def warm_store(tmp_path_factory) -> TrajectoryStore:
    out = tmp_path_factory.mktemp("warm_store") / "data"
    generate(_config(out), guesses=WarmStarts(""))
    return TrajectoryStore.open(out)


@pytest.mark.slow
def test_warm_started_generation_converges_where_cold_does_in_fewer_iterations(reference, warm_store):
    from trajdiffuser.diffusion.student import weights_sha256
    from trajdiffuser.diffusion.checkpoint import SHIPPED_MODEL

    info, cold = warm_store.info(), reference.info()
    assert info["warm_start"]["model_sha256"] == weights_sha256(SHIPPED_MODEL)
    assert info["warm_start"]["sampler"] == "distilled"
    assert info["status_counts"] == cold["status_counts"]  # seed 3: the same 9 converge, 1 infeasible
    by_start = info["converged_by_start"]
    assert by_start["cold"] == 0 and by_start["warm"] + by_start["cold_fallback"] == info["n_converged"]
    assert by_start["warm"] >= info["n_converged"] - 1
    warm, ref = warm_store.read(), reference.read()
    assert warm["index"].tolist() == ref["index"].tolist()
    # every converged record passed the optimizer's nonlinear check; most reach the cold optimum
    same_optimum = np.abs(warm["t_f"] - ref["t_f"]) < 1e-3
    assert same_optimum.sum() >= len(same_optimum) - 2
    assert np.median(warm["iterations"]) <= 0.6 * np.median(ref["iterations"])


@pytest.mark.slow
def test_warm_started_generation_resumes_to_the_same_store(warm_store, tmp_path):
    out = tmp_path / "data"
    generate(_config(out, n=4, workers=1), guesses=WarmStarts(""))
    summary = generate(_config(out), guesses=WarmStarts(""))
    assert summary.n_skipped == 4 and summary.n_solved == N - 4
    assert TrajectoryStore.open(out).fingerprint() == warm_store.fingerprint()


@pytest.mark.slow
def test_cold_and_warm_started_stores_do_not_mix(reference, warm_store, tmp_path, capsys):
    with pytest.raises(StoreError, match="different warm_start"):
        generate(_config(reference.path), guesses=WarmStarts(""))
    with pytest.raises(StoreError, match="different warm_start"):
        generate(_config(warm_store.path))
    assert main(["generate", "--n", "2", "--seed", "0", "--out", str(tmp_path / "d"),
                 "--warm-start", str(tmp_path / "no-model")]) == 2
    assert "not a trajdiffuser model directory" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # refused before the store is made


@pytest.mark.slow
def test_a_store_from_before_the_start_array_reads_as_cold(reference, tmp_path):
    import shutil

    out = tmp_path / "data"
    shutil.copytree(reference.path, out)
    shutil.rmtree(out / "start")
    old = TrajectoryStore.open(out)
    assert old.fingerprint() == reference.fingerprint()
    assert old.read(status=None, fields=["start"])["start"].tolist() == [0] * N
    assert old.info()["converged_by_start"]["cold"] == reference.info()["n_converged"]
    generate(_config(out, n=N + 2))  # resumes, writing the arrays it has
    assert TrajectoryStore.open(out).info()["n_total"] == N + 2


def test_generate_draws_from_the_ranges_of_a_distribution_file(tmp_path, capsys):
    from trajdiffuser.problem import Distribution

    ranges = tmp_path / "corner.json"
    ranges.write_text(json.dumps({"T_max": [9.0, 10.0], "delta_max_deg": [80, 90]}))
    out = tmp_path / "data"
    assert main(["generate", "--n", "3", "--seed", "0", "--out", str(out), "--workers", "1",
                 "--distribution", str(ranges)]) == 0
    store = TrajectoryStore.open(out)
    dist = Distribution.from_file(ranges)
    assert store.meta["distribution"] == dist.to_dict()
    assert store.info()["distribution_changes"] == {"T_max": [9.0, 10.0], "delta_max_deg": [80.0, 90.0]}
    for i, p in zip(store.read(None)["index"], store.problems(None)):
        assert 9.0 <= p.T_max <= 10.0 and 80 <= p.delta_max_deg <= 90
        assert p == sample_problem(0, int(i), dist)
    capsys.readouterr()
    assert main(["generate", "--n", "3", "--seed", "0", "--out", str(out)]) == 2  # the paper's ranges: refused
    assert "different distribution" in capsys.readouterr().err
    for bad, says in (({"T_mx": [1, 2]}, "did you mean 'T_max'"), ({"T_min": [0.5, 4]}, "T_min"),
                      ({"m_dry": [3, 1]}, "low <= high"), ({"delta_max_deg": 45}, "must be a range")):
        ranges.write_text(json.dumps(bad))
        assert main(["generate", "--n", "2", "--seed", "0", "--out", str(tmp_path / "bad"),
                     "--distribution", str(ranges)]) == 2
        assert says in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()
