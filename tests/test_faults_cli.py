"""Fault injection at the command line and the library's edges: bad files, bad values, sizes that
would exhaust memory, output names that would be silently changed. Each case must end in exit 2
and one short line naming what is wrong (no traceback), before any long work starts.

Run in-process (trajdiffuser.cli.main): an exception that escaped would fail the test itself.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from trajdiffuser.cli import main
from trajdiffuser.errors import EXCERPT_CHARS, UserError
from trajdiffuser.layout import Trajectory
from trajdiffuser.problem import MAX_K, Problem, sample_problem

MAX_LINE = 300  # a one-line error is short


@pytest.fixture(scope="module")
def problem_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("problem") / "p.json"
    path.write_text(sample_problem(0, 1).to_json())
    return path


def fails(capsys, argv: list[str], *needles: str, max_line: int = MAX_LINE) -> str:
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 2, (code, err)
    lines = err.splitlines()
    assert len(lines) == 1 and len(lines[0]) <= max_line, err[:2000]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# --- problem files ------------------------------------------------------------------------

def test_binary_problem_file(tmp_path, capsys):
    path = tmp_path / "p.json"
    path.write_bytes(bytes(range(256)) * 8)
    fails(capsys, ["solve", path], "not UTF-8")


def test_deeply_nested_problem_file(tmp_path, capsys):
    path = tmp_path / "p.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    fails(capsys, ["solve", path], "nested too deeply")


def test_endless_and_oversized_problem_files(tmp_path, capsys):
    fails(capsys, ["solve", "/dev/zero"], "larger than")  # read with a bound: no 2.4 GB
    big = tmp_path / "big.json"
    big.write_text(json.dumps({"r0": [1.0] * 400_000}))
    fails(capsys, ["solve", big], "larger than")


def test_a_huge_bad_value_is_not_echoed(tmp_path, capsys):
    doc = json.loads(sample_problem(0, 1).to_json())
    doc["m_wet"] = "x" * 500_000  # a 0.5 MB string, within the size limit
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    line = fails(capsys, ["solve", path], "m_wet")
    assert len(line) < 200 + EXCERPT_CHARS
    doc = json.loads(sample_problem(0, 1).to_json())
    doc["r0"] = list(range(50_000))
    path.write_text(json.dumps(doc))
    fails(capsys, ["solve", path], "r0")


@pytest.mark.parametrize("K", [MAX_K + 1, 10_000, 10**12])
def test_K_has_an_upper_limit(tmp_path, capsys, K):
    doc = json.loads(sample_problem(0, 1).to_json())
    doc["K"] = K
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    fails(capsys, ["solve", path], "'K'", str(MAX_K))


# --- guess files --------------------------------------------------------------------------

def test_bad_guess_files(tmp_path, problem_file, capsys):
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    fails(capsys, ["solve", problem_file, "--init", empty], "empty.npz")
    good = tmp_path / "good.npz"
    Trajectory(np.ones((17, 20)), 5.0).save_npz(good)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:100])
    fails(capsys, ["solve", problem_file, "--init", truncated], "truncated.npz")
    npy = tmp_path / "guess.npy"
    np.save(npy, np.ones((17, 20)))
    fails(capsys, ["solve", problem_file, "--init", npy], ".npy")
    strings = tmp_path / "strings.npz"
    np.savez(strings, z=np.ones((17, 20)), t_f=np.array(["five"]))
    fails(capsys, ["solve", problem_file, "--init", strings], "t_f")
    fails(capsys, ["solve", problem_file, "--init", tmp_path], "folder")


def test_a_guess_round_trips_through_save_npz(tmp_path):
    t = Trajectory(np.ones((17, 20)), 5.0)
    path = t.save_npz(tmp_path / "g.npz")
    assert path == tmp_path / "g.npz" and zipfile.is_zipfile(path)
    back = Trajectory.load_npz(path)
    assert back.t_f == 5.0 and np.array_equal(back.z, t.z)


# --- output names: write what is said, or refuse -------------------------------------------

def test_solve_out_must_be_an_npz_file_name(tmp_path, problem_file, capsys):
    fails(capsys, ["solve", problem_file, "--out", tmp_path], "folder")
    fails(capsys, ["solve", problem_file, "--out", tmp_path / "sol.txt"], ".npz")
    assert not list(tmp_path.iterdir())  # refused before solving: nothing written
    assert main(["solve", str(problem_file), "--out", str(tmp_path / "sol.npz")]) == 0
    out = capsys.readouterr().out
    assert f"wrote {tmp_path / 'sol.npz'}" in out and (tmp_path / "sol.npz").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["sol.npz"]


def test_sample_out_must_be_an_npz_file_name(tmp_path, capsys):
    fails(capsys, ["sample", "--n", "2", "--out", tmp_path / "smp"], ".npz")
    assert not list(tmp_path.iterdir())


# --- sampling sizes and settings -----------------------------------------------------------

def test_sampling_limits(tmp_path, problem_file, capsys):
    out = tmp_path / "s.npz"
    fails(capsys, ["sample", "--problem", problem_file, "--steps", "5000", "--out", out], "steps", "1000")
    fails(capsys, ["sample", "--problem", problem_file, "--n", "100001", "--out", out], "100000")
    fails(capsys, ["land", problem_file, "--samples", "100000", "--out", tmp_path / "land"], "samples", "1024")


def test_the_guidance_limit_is_checked_and_reported(tmp_path, problem_file, capsys):
    """--guidance-below: a level of the schedule, for the model's own draws only; the draw's
    report names the limit it ran with."""
    out = tmp_path / "s.npz"
    for bad in ("1000", "-1", "abc", "1.5"):
        fails(capsys, ["sample", "--problem", problem_file, "--n", "1", "--guidance-below", bad, "--out", out],
              "guidance-below")
    fails(capsys, ["sample", "--problem", problem_file, "--compose", "product:stc_aoa", "--guidance-below", "100",
                   "--out", out], "guidance-below", "composed")
    assert not out.exists()
    for asked, reported in ((None, 400), ("999", 999), ("100", 100)):
        extra = [] if asked is None else ["--guidance-below", asked]
        assert main(["sample", "--problem", str(problem_file), "--n", "1", "--steps", "3", "--out",
                     str(tmp_path / f"s{reported}.npz"), "--json", *extra]) == 0
        assert json.loads(capsys.readouterr().out)["guidance_below"] == reported


def test_sampling_in_chunks_keeps_small_calls_unchanged(monkeypatch):
    """A call larger than a chunk is drawn in chunks (bounded memory); a call that fits one
    chunk is the same batch as before."""
    from trajdiffuser.diffusion import TrajDiffuser, model as model_module

    m = TrajDiffuser.load()
    p = sample_problem(0, 1)
    whole = m.sample(p, n=6, steps=2, seed=4)
    monkeypatch.setattr(model_module, "SAMPLE_CHUNK", 4)
    chunked = m.sample(p, n=6, steps=2, seed=4)
    assert chunked.z.shape == (6, 17, 20)
    # DDIM is deterministic given the start noise, which is drawn once for all n
    np.testing.assert_allclose(chunked.z, whole.z, atol=1e-4)


def test_deeply_nested_composition(tmp_path, problem_file, capsys):
    spec = '{"energy": "stc_aoa"}'
    for _ in range(3000):
        spec = '{"op": "product", "terms": [' + spec + ']}'
    deep = tmp_path / "deep.json"
    deep.write_text(spec)
    fails(capsys, ["sample", "--problem", problem_file, "--compose", deep, "--out", tmp_path / "s.npz"], "nested")
    spec = '{"energy": "stc_aoa"}'
    for _ in range(40):  # parses, but deeper than any composition needs
        spec = '{"op": "product", "terms": [' + spec + ']}'
    deep.write_text(spec)
    fails(capsys, ["sample", "--problem", problem_file, "--compose", deep, "--out", tmp_path / "s.npz"], "deep")


def test_threads_setting_is_validated(monkeypatch, problem_file, capsys):
    monkeypatch.setenv("TRAJDIFFUSER_THREADS", "many")
    fails(capsys, ["solve", problem_file], "TRAJDIFFUSER_THREADS")
    monkeypatch.delenv("TRAJDIFFUSER_THREADS")
    code = main(["problem", "--threads", "0"])
    assert code == 2


# --- the library's API ---------------------------------------------------------------------

def test_solve_accepts_a_pair_and_refuses_other_types():
    from trajdiffuser.optimizer import solve

    p = sample_problem(0, 1)
    cold = solve(p)
    warm = solve(p, warm_start=(cold.trajectory.z, cold.trajectory.t_f))
    assert warm.converged and warm.warm_start and abs(warm.t_f - cold.t_f) < 1e-4
    with pytest.raises(TypeError, match="warm_start"):
        solve(p, warm_start="guess.npz")
    with pytest.raises(TypeError, match="Problem"):
        solve(p.to_dict())


def test_library_errors_do_not_speak_in_cli_flags():
    from trajdiffuser.compose import parse_spec
    from trajdiffuser.problem import problem_seed

    for call in (lambda: problem_seed(-1, 0), lambda: parse_spec("product:nonsense")):
        with pytest.raises(UserError) as info:
            call()
        assert "--" not in str(info.value), str(info.value)


def test_problem_from_json_names_the_source():
    with pytest.raises(UserError, match="mine.json"):
        Problem.from_json("{", where="mine.json")


# --- found by a hostile probe of the CLI (2026-12-17) ---------------------------------------

def test_a_figure_never_replaces_an_input_or_a_store_file(tmp_path, problem_file, capsys):
    victim = tmp_path / "problem.json"
    victim.write_text(problem_file.read_text())
    before = victim.read_bytes()
    fails(capsys, ["solve", victim, "--plot", victim], ".png")  # the input itself
    fails(capsys, ["solve", victim, "--plot", tmp_path / "model.safetensors"], ".png")
    link = tmp_path / "link.png"
    link.symlink_to(victim)
    fails(capsys, ["solve", victim, "--plot", link], "symbolic link")
    assert victim.read_bytes() == before


def test_a_tiny_guess_file_claiming_a_huge_array_is_refused_from_its_header(tmp_path, problem_file, capsys):
    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, z=np.zeros((17, 400_000)), t_f=np.array(3.0))
    assert bomb.stat().st_size < 200_000
    fails(capsys, ["solve", problem_file, "--init", bomb], "far larger")


def test_absurd_numbers_in_files_and_options(tmp_path, problem_file, capsys):
    text = problem_file.read_text().rstrip().rstrip("}") + ', "K": 1' + "0" * 5000 + "}"
    path = tmp_path / "p.json"
    path.write_text(text)  # an integer beyond Python's int-from-string limit (4,300 digits)
    fails(capsys, ["solve", path], "cannot be read")
    fails(capsys, ["sample", "--seed", str(2**64), "--n", "2", "--out", tmp_path / "s.npz"], "--seed")
    fails(capsys, ["sample", "--seed", "-1", "--n", "2", "--out", tmp_path / "s.npz"], "--seed")
    fails(capsys, ["sample", "--sampler", "mala", "--mcmc-steps", "100000000", "--out", tmp_path / "s.npz"],
          "--mcmc-steps")
    fails(capsys, ["sample", "--sampler", "mala", "--step-size", "inf", "--out", tmp_path / "s.npz"], "--step-size")


def test_a_near_zero_dry_mass_is_answered_not_crashed(tmp_path):
    from trajdiffuser.optimizer import solve

    r = solve(sample_problem(0, 1).replace(m_dry=1e-300))
    assert r.status in ("converged", "infeasible", "max_iterations", "solver_error", "time_limit")


def test_empty_paths_and_pipes_are_refused(tmp_path, problem_file, capsys):
    import os

    fails(capsys, ["land", problem_file, "--out", ""], "--out")
    fails(capsys, ["solve", problem_file, "--init", ""], "--init")
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    fails(capsys, ["solve", fifo], "not a regular file")  # would block forever on open


def test_a_network_that_cannot_be_built_is_one_line(small_store, tmp_path, capsys):
    for dims in ("8,16,32,64,128,256", "100000,100000"):
        fails(capsys, ["train", "--data", small_store.path, "--out", tmp_path / dims.replace(",", "_"),
                       "--steps", "1", "--batch", "2", "--dims", dims], "network")


def test_a_huge_unknown_key_is_not_echoed(tmp_path, problem_file, capsys):
    doc = json.loads(problem_file.read_text())
    doc["k" * 500_000] = 1
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    fails(capsys, ["solve", path], "not a known field", max_line=600)  # the allowed fields are listed


# --- finished results -------------------------------------------------------------------

def test_a_finished_result_is_not_replaced_without_overwrite(tmp_path, problem_file, capsys):
    """Each command that writes a result refuses, before any work, a file that exists, a folder
    of its own that is not empty, or (land, demo) a folder that holds its earlier results;
    --overwrite replaces them."""
    sol, samples, landing = tmp_path / "sol.npz", tmp_path / "s.npz", tmp_path / "land"
    commands = [(["solve", problem_file, "--out", sol], sol),
                (["sample", "--problem", problem_file, "--n", "1", "--out", samples], samples),
                (["land", problem_file, "--out", landing], landing / "report.json")]
    for argv, written in commands:
        assert main([str(a) for a in argv]) == 0, argv
        capsys.readouterr()
        before = written.read_bytes()
        fails(capsys, argv, "--overwrite")
        assert written.read_bytes() == before, argv  # untouched
        assert main([str(a) for a in argv + ["--overwrite"]]) == 0, argv
        capsys.readouterr()
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "mine.txt").write_text("not this tool's")
    for argv in (["report", "--out", tmp_path / "notes"], ["evaluate", "compose", "--out", tmp_path / "notes"],
                 ["evaluate", "samples", "--data", tmp_path, "--out", tmp_path / "notes"]):
        fails(capsys, argv, "not empty")  # folders all theirs: anything in them is refused
    assert (tmp_path / "notes" / "mine.txt").read_text() == "not this tool's"
    # land / demo share a folder with other files: only their own earlier results are refused
    assert main(["land", str(problem_file), "--out", str(tmp_path / "notes")]) == 0
    capsys.readouterr()
    fails(capsys, ["demo", "--out", tmp_path / "notes"], "report.json", "--overwrite")
    # before any work: the output is refused before the model is looked for
    fails(capsys, ["land", problem_file, "--out", landing, "--model", tmp_path / "missing"], "earlier run")
    fails(capsys, ["land", problem_file, "--out", sol], "is a file")
    # an --overwrite landing leaves no earlier run's figure behind
    assert main(["land", str(problem_file), "--out", str(landing), "--plot", "--overwrite"]) == 0
    assert (landing / "trajectory.png").exists()
    assert main(["land", str(problem_file), "--out", str(landing), "--overwrite"]) == 0
    assert not (landing / "trajectory.png").exists()
    capsys.readouterr()
    plot = tmp_path / "fig.png"
    plot.write_bytes(b"mine")
    fails(capsys, ["solve", problem_file, "--plot", plot], "exists")
    fails(capsys, ["data", "plot", tmp_path, "--out", plot], "exists")
    assert plot.read_bytes() == b"mine"
    (tmp_path / "empty").mkdir()  # an empty folder is no result: written into
    assert main(["land", str(problem_file), "--out", str(tmp_path / "empty")]) == 0


def test_duplicate_keys_in_a_problem_file_are_refused(tmp_path, problem_file, capsys):
    text = problem_file.read_text()
    dup = tmp_path / "dup.json"
    dup.write_text(text.replace("{", '{"T_max": 3.0, ', 1))  # json would keep the later one silently
    fails(capsys, ["solve", dup], "T_max", "twice")


@pytest.mark.parametrize("field,value,needle", [("K", 10**9, "net K"), ("emb_dim", 10**8, "net emb_dim"),
                                               ("dims", [10**7, 64, 128], "net dims"),
                                               ("rows", [0] * 10**6, "net rows"),
                                               ("dims", [1024, 1024, 1024], "wrong shape")])
def test_a_model_json_asking_for_a_huge_network_is_refused_before_it_is_built(tmp_path, problem_file, capsys,
                                                                          field, value, needle):
    """Each size is bounded, and a network within the bounds is compared with the weights file on
    the meta device first: a description larger than its weights allocates nothing."""
    import shutil

    from trajdiffuser.diffusion.checkpoint import SHIPPED_MODEL

    model = tmp_path / "model"
    shutil.copytree(SHIPPED_MODEL, model)
    doc = json.loads((model / "model.json").read_text())
    doc["net"][field] = value
    (model / "model.json").write_text(json.dumps(doc))
    line = fails(capsys, ["sample", "--model", model, "--problem", problem_file, "--n", "1",
                          "--out", tmp_path / "s.npz"], needle)
    assert "allocat" not in line


def test_bench_startup_lands_each_repeat_into_a_new_folder(monkeypatch):
    """bench startup runs `land` several times: each run must be a user's first (a folder of
    its own), not refused as a rerun. Run in-process here (the bench spawns processes)."""
    from trajdiffuser import bench

    calls = []

    def in_process(argv):
        calls.append(argv)
        assert main(argv) in (0, 1), argv  # 1: did not converge, still a measurement
        return 0.0

    monkeypatch.setattr(bench, "_process_wall", in_process)
    out = bench.bench_startup(repeats=2)
    landings = [argv[argv.index("--out") + 1] for argv in calls if argv[0] == "land"]
    assert len(landings) == 2 == len(set(landings)) and out["land"]["runs_s"] == [0.0, 0.0]
