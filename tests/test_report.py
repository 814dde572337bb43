"""`trajdiffuser report --budget small` with the shipped model: every section, one HTML page."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from trajdiffuser.cli import main
from trajdiffuser.errors import UserError


# ---------------------------------------------------------------------------------------
# `report --budget small`, generated once for the module; one test per section
# ---------------------------------------------------------------------------------------

SECTIONS = ["optimizer", "warm-start", "landing", "sample-quality", "optimality", "runtime", "compose",
            "provenance"]  # the page's sections (their ids), in order


def _small():
    from trajdiffuser.evaluate.report import BUDGETS

    return BUDGETS["small"]


@pytest.fixture(scope="module")
def small_report(tmp_path_factory):
    """(out dir, report.json, report.html) of one `trajdiffuser report --budget small` run."""
    out = tmp_path_factory.mktemp("report") / "report"
    assert main(["report", "--out", str(out), "--budget", "small"]) == 0
    return out, json.loads((out / "report.json").read_text()), (out / "report.html").read_text()


def _is_rate(x) -> bool:
    return x is not None and 0.0 <= x <= 1.0


def _feasible_heldout(n: int, seed: int = 2) -> int:
    from trajdiffuser.problem import sample_problem

    return sum(sample_problem(seed, i).infeasibility_reason() is None for i in range(n))


@pytest.mark.slow
def test_report_records_what_made_it(small_report):
    import os

    from trajdiffuser import __version__

    out, r, _ = small_report
    assert set(r) >= {"solve", "warmstart", "landing", "samples", "sample_variants", "optimality", "runtime",
                      "compose", "machine", "model"}
    assert r["budget"] == "small" and r["version"] == __version__ and r["wall_s"] > 0
    assert r["machine"]["cpus"] == os.cpu_count()
    assert r["model"]["dataset"]["root_seed"] == 1  # the shipped model; held-out seed is 2
    assert r["model"]["dataset"]["n_train"] > 0 and r["model"]["train"]["step"] > 0
    assert (out / "heldout-seed2").is_dir()


@pytest.mark.slow
def test_report_cold_solves(small_report):
    s = small_report[1]["solve"]
    assert s["n"] == s["n_problems"] == _small()["solve_n"] and s["seed"] == 2 and s["solver"] == "clarabel"
    assert sum(s["statuses"].values()) == s["n_problems"]
    assert s["n_tw_ge_1_05"] <= s["n_tw_ge_1"] <= s["n_problems"]
    assert s["n_tw_ge_1_05_proven_infeasible"] <= s["n_tw_ge_1_05"]
    converged = s["statuses"].get("converged", 0)
    assert converged >= 1, s["statuses"]  # held-out problems of the training distribution: SCvx solves some
    for key in ("converged_rate_tw_ge_1", "converged_rate_tw_ge_1_05"):
        assert _is_rate(s[key]), key
    assert s["converged_rate_tw_ge_1"] * s["n_tw_ge_1"] <= converged + 1e-9
    assert len(s["failures"]) == s["n_problems"] - converged - s["statuses"].get("infeasible", 0)
    it, wall = s["iterations_converged"], s["wall_s_converged"]
    assert 1 <= it["median"] <= it["p90"] <= it["max"] <= 50  # scvx.Settings.max_iterations
    assert 0 < wall["median"] <= wall["p90"] <= wall["max"]
    assert s["compile_s"] > 0 and all(v >= 0 for v in s["time_split_median_s"].values())


@pytest.mark.slow
def test_report_warm_starts(small_report):
    w = small_report[1]["warmstart"]
    assert w["n"] == _small()["warm_n"] and w["seed"] == 2 and w["trained_on_seed"] == 1 and w["samples"] >= 1
    c, h = w["cold"], w["warm"]
    for run in (c, h):
        assert run["n_tw_ge_1"] == c["n_tw_ge_1"] <= w["n"]
        assert 0 <= run["converged"] <= run["n_tw_ge_1"]
        assert run["converged_rate"] == pytest.approx(run["converged"] / run["n_tw_ge_1"])
        assert run["iterations_median"] >= 1 and 0 < run["wall_median_s"] <= run["wall_p90_s"]
    # land falls back to the same cold solve when no warm start converges: it never converges less
    assert h["converged"] >= c["converged"]
    assert c["iterations_median"] <= 50  # scvx.Settings.max_iterations (land's sums its tries and fallback)
    assert 0 <= h["fallbacks"] <= h["n_tw_ge_1"] and h["sample_median_s"] > 0
    ratios = w["ratios"]
    assert ratios["iterations"] == pytest.approx(h["iterations_median"] / c["iterations_median"])
    assert ratios["wall"] == pytest.approx(h["wall_median_s"] / c["wall_median_s"])
    assert ratios["wall_paired_median"] > 0
    t = w["t_f_warm_vs_cold"]  # the same problem's optima, from two starts: about the same final time
    assert 1 <= t["n"] <= c["converged"] and _is_rate(t["fraction_warm_lower"])
    assert abs(t["median_relative"]) < 0.05


@pytest.mark.slow
def test_report_landing(small_report):
    """The page's one landing: land on the first held-out problem it solves, against a cold start."""
    from trajdiffuser.evaluate.report import LANDING_CANDIDATES
    from trajdiffuser.problem import Problem, sample_problem

    out, r, _ = small_report
    L = r["landing"]
    assert L["seed"] == 2 and L["index"] is not None and 0 <= L["index"] < LANDING_CANDIDATES
    problem = Problem.from_dict(L["problem"])
    assert problem == sample_problem(2, L["index"])
    assert L["thrust_to_weight"] == pytest.approx(problem.thrust_to_weight) and L["thrust_to_weight"] >= 1
    assert L["converged"] and L["status"] == "converged" and L["check"]["passed"]
    assert problem.m_dry < L["m_final"] < problem.m_wet and L["t_f"] > 0  # fuel was burnt, none was made
    assert L["iterations"] >= 1 and L["sample_s"] > 0 and L["wall_s"] >= L["solve_s"] > 0
    if not L["fallback"]:  # the warm start that converged is the last one tried
        assert L["tried"][-1]["status"] == "converged" and L["iterations"] == L["tried"][-1]["iterations"]
    cold = L["cold"]
    assert cold["converged"]
    # the same optimum from both starts, the warm one in no more iterations (the figure's caption says so)
    assert L["t_f"] == pytest.approx(cold["t_f"], rel=1e-3) and L["m_final"] == pytest.approx(cold["m_final"], rel=1e-3)
    assert L["iterations"] <= cold["iterations"]
    assert L["figures"] == ["landing_warm.png", "landing_cold.png"]
    for name in L["figures"]:
        assert (out / name).read_bytes()[:4] == b"\x89PNG" and (out / name).with_suffix(".svg").stat().st_size > 0


@pytest.mark.slow
def test_report_sample_quality(small_report):
    from trajdiffuser.evaluate.metrics import STATE_GROUPS
    from trajdiffuser.sampling_plan import DDIM_SPACING, DDIM_STEPS, GUIDANCE
    from trajdiffuser.evaluate.samples import FIRST_INTERVAL_TARGET, T_F_TARGET, VIOLATION_RATIO_TARGET

    out, r, _ = small_report
    q = r["samples"]
    assert q["n_problems"] == _small()["eval_problems"] and q["samples_per_problem"] == _small()["eval_samples"]
    assert q["sampler"] == "ddim" and q["project_iterations"] == 0
    assert list(q["dynamics_violation"]) == list(STATE_GROUPS)
    for g, v in q["dynamics_violation"].items():
        assert 0 <= v["diffusion_mean"] < math.inf and 0 < v["straight_line_mean"] < math.inf, g
        assert v["ratio"] == pytest.approx(v["diffusion_mean"] / v["straight_line_mean"])
        assert v["meets_target"] == (v["ratio"] <= VIOLATION_RATIO_TARGET)
    assert q["dynamics_target_met"] == all(v["meets_target"] for v in q["dynamics_violation"].values())
    t = q["t_f_relative_error"]
    assert 0 <= t["median"] < 0.5 and 0 <= t["mean"] and _is_rate(t["fraction_within_target"])  # t_f near the optimum's
    assert q["t_f_target_met"] == (t["median"] <= T_F_TARGET)
    first = q["first_interval"]
    assert 0 <= first["median"] <= first["max"] and first["meets_target"] == (first["median"] <= FIRST_INTERVAL_TARGET)
    assert (q["steps"], q["spacing"], q["guidance"]) == (DDIM_STEPS, DDIM_SPACING, GUIDANCE)  # the default plan
    assert 0 <= q["quaternion_norm_error"]["mean"] <= q["quaternion_norm_error"]["max"] < 0.1  # near unit norm
    assert _is_rate(q["mass_increase_fraction"]) and _is_rate(q["invalid_t_f_fraction"])
    saved = json.loads((out / "samples" / "evaluation.json").read_text())
    assert saved["dynamics_violation"] == q["dynamics_violation"]
    for png in ("samples/dynamics_violation.png", "samples/comparison.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    variants = r["sample_variants"]
    assert set(variants) == {"ddim, projected (6 Gauss-Newton steps)", "distilled (one pass)"}  # shipped student
    projected = variants["ddim, projected (6 Gauss-Newton steps)"]
    assert projected["project_iterations"] == 6
    assert projected["n_problems"] == q["n_problems"]
    for g in STATE_GROUPS:  # Gauss-Newton steps onto the dynamics leave less violation than the raw samples
        raw, after = (v["dynamics_violation"][g]["diffusion_mean"] for v in (q, projected))
        assert after < raw or max(raw, after) < 1e-12, g  # (none left to remove: the simulated mass)
    assert variants["distilled (one pass)"]["sampler"] == "distilled"


@pytest.mark.slow
def test_report_degree_of_optimality(small_report):
    from trajdiffuser.evaluate.paper import PAPER_MSE, WIDEST_BOUNDS

    opt = small_report[1]["optimality"]
    assert set(opt) == {"paper", "paper_vehicle", "paper_data", "conditional", "conditional_projected",
                        "paper_distilled", "conditional_distilled"}
    feasible = _feasible_heldout(_small()["mse_n"])
    for key, run in opt.items():
        statuses = run["statuses"]
        if key == "paper_data":  # the samples: the seed's problems the optimizer solves
            data = run["data"]["statuses"]
            assert sum(data.values()) == run["data"]["n_problems"] == _small()["mse_n"], key
            assert run["n_samples"] == data.get("converged", 0) <= _feasible_heldout(_small()["mse_n"], seed=0), key
        else:
            expected = feasible if key.startswith("conditional") else _small()["mse_n"]
            assert run["n_samples"] == expected and run["data"] is None, key
        assert sum(statuses.values()) == run["n_samples"], key
        assert run["n_converged"] == run["statuses"].get("converged", 0) <= run["n_samples"], key
        assert list(run["table"]) == list(PAPER_MSE), key
        for name, row in run["table"].items():
            assert row["paper_mse"] == PAPER_MSE[name]
            if run["n_converged"] == 0:
                assert row["mse"] is None and not row["below_paper"]
                continue
            assert 0 <= row["mse"] < math.inf and row["std"] >= 0, (key, name)
            assert row["below_paper"] == (row["mse"] < row["paper_mse"]), (key, name)
        for name in ("q0", "q1", "q2", "q3"):  # unit quaternions are at most 2 apart per component
            assert run["table"][name]["mse"] is None or run["table"][name]["mse"] <= 4.0
        assert run["all_below_paper"] == bool(run["n_converged"]
                                              and all(r["below_paper"] for r in run["table"].values()))
        tt = run["thrust_and_time"]
        if run["n_converged"] == 0:
            assert tt is None
            continue
        if key.startswith("paper"):  # optima posed with the widest bounds: T_min <= |T| <= T_max
            assert (WIDEST_BOUNDS["T_min"] - 1e-6 <= tt["thrust_norm_optimum_mean"]
                    <= WIDEST_BOUNDS["T_max"] + 1e-6), key
        # (|a| - |b|)^2 <= |a - b|^2 node by node: the magnitude's MSE is at most the three rows' sum
        rows_sum = sum(run["table"][name]["mse"] for name in ("Tz", "Tx", "Ty"))
        assert 0 <= tt["thrust_norm_mse"] <= rows_sum + 1e-9, key
        assert tt["t_f_sample_mean"] > 0 and tt["t_f_optimum_mean"] > 0 and tt["t_f_ratio_median"] > 0, key
    assert opt["conditional_projected"]["project_iterations"] == 6
    assert opt["paper_distilled"]["sampler"] == opt["conditional_distilled"]["sampler"] == "distilled"
    assert opt["conditional"]["n_converged"] >= 1  # held-out problems re-converge from their own samples


@pytest.mark.slow
def test_report_runtime(small_report):
    from trajdiffuser.evaluate.paper import PAPER_RUNTIME_S

    out, r, _ = small_report
    rt, b = r["runtime"], _small()
    assert rt["workers"] == 2 and [row["n"] for row in rt["rows"]] == list(b["runtime_counts"])
    assert rt["repeats"] == b["runtime_repeats"]
    for row in rt["rows"]:
        n = row["n"]
        assert row.get("diffusion_ddpm_s") is None  # the small budget leaves DDPM out
        for key in ("diffusion_ddim_s", "optimizer_sequential_s", "optimizer_pool_s"):
            times = row[f"{key}_repeats"]  # each point: the median of its repeats
            assert len(times) == rt["repeats"] and min(times) > 0, (n, key)
            assert row[key] == pytest.approx(float(np.median(times))), (n, key)
        assert 0 <= row["optimizer_sequential_converged"] <= n
        # the pool solves the same problems with the same solver: the same ones converge
        assert row["optimizer_pool_converged"] == row["optimizer_sequential_converged"]
        assert row["paper_diffusion_s"] == PAPER_RUNTIME_S["diffusion"][n]
        assert row["paper_optimizer_s"] == PAPER_RUNTIME_S["optimizer"][n]
    one, ten = rt["rows"]
    assert ten["optimizer_sequential_s"] > one["optimizer_sequential_s"]  # ten solves take longer than one
    assert (out / "runtime.png").read_bytes()[:4] == b"\x89PNG" and (out / "runtime.svg").stat().st_size > 0


@pytest.mark.slow
def test_report_composition(small_report):
    out, r, _ = small_report
    c = r["compose"]
    assert c["budget"] == "small"
    for key in ("stc", "stc_stress"):
        for name, row in c[key]["rows"].items():
            assert row["nodes"] == 8 * 20 and 0 <= row["violated_nodes"] <= row["nodes"], (key, name)
            assert row["violation_percent"] == pytest.approx(100 * row["violated_nodes"] / row["nodes"])
    assert c["bound"]["n_optimizer"] <= _small()["heldout_n"]  # the report's own held-out store
    targets = c["targets"]
    assert targets["product_mcmc_violation_le_1pct"]["met"] == (targets["product_mcmc_violation_le_1pct"]["value"] <= 1)
    assert targets["negation_violation_le_0.6pct"]["met"] == (targets["negation_violation_le_0.6pct"]["value"] <= 0.6)
    assert targets["dynamics_ratio_le_1.2"]["met"] == (targets["dynamics_ratio_le_1.2"]["value"] <= 1.2)
    assert json.loads((out / "compose" / "compose.json").read_text())["targets"] == targets
    for png in ("stc_violation.png", "stc_violation_stress.png", "bound.png", "drag_positions.png",
                "drag_velocity.png"):
        assert (out / "compose" / png).read_bytes()[:4] == b"\x89PNG"


def _element(page: str, tag: str, ident: str) -> str:
    import re

    found = re.findall(rf'<{tag} id="{ident}".*?</{tag}>', page, re.S)
    assert len(found) == 1, (tag, ident, len(found))
    return found[0]


def _flags(html_text: str) -> tuple[int, int]:
    return html_text.count('class="met"'), html_text.count('class="missed"')


@pytest.mark.slow
def test_report_html_is_one_self_contained_page_of_every_section(small_report):
    import base64
    import re

    out, r, page = small_report
    assert re.findall(r'<section id="([\w-]+)"><h2>', page) == SECTIONS
    assert "paper" in page and "<script" not in page
    # numbered figures and tables: every placeholder and cross-reference resolved
    assert "⟦" not in page and "Figure ?" not in page and "Table ?" not in page
    figures = re.findall(r'<figure id="fig-([\w-]+)"', page)
    assert len(figures) == len(set(figures)) == 2 + 2 + 1 + 5  # landing, samples, runtime, composition
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(images) == len(figures) and all(base64.b64decode(d)[:4] == b"\x89PNG" for d in images)
    for rel in re.findall(r'<a href="([^"#]+\.(?:png|svg))">', page):  # the PNG and SVG links lead to files
        assert (out / rel).stat().st_size > 0, rel
    # the warm-start table's met / missed cells are the targets of the values beside them
    w = r["warmstart"]
    flags = [w["warm"]["converged_rate"] >= w["cold"]["converged_rate"], w["ratios"]["iterations"] <= 0.5,
             w["ratios"]["wall"] <= 0.7, w["warm"]["wall_median_s"] <= 0.3]
    assert _flags(_element(page, "table", "tab-warm")) == (sum(flags), len(flags) - sum(flags))
    groups = [v["meets_target"] for v in r["samples"]["dynamics_violation"].values()]
    assert _flags(_element(page, "table", "tab-violation")) == (sum(groups), len(groups) - sum(groups))
    targets = [v["met"] for v in r["compose"]["targets"].values()]
    assert _flags(_element(page, "table", "tab-compose-targets")) == (sum(targets), len(targets) - sum(targets))
    # the optimality table: one row per variable of the paper's table (a summary, the samples' and
    # optima's mean |T| and t_f), a column per protocol
    mse = _element(page, "table", "tab-mse")
    assert mse.count("<tr>") == 1 + 16 + 1 + 2 and mse.count("<th>") == 2 + len(r["optimality"])
    assert _element(page, "table", "tab-runtime").count("<tr>") == 1 + len(r["runtime"]["rows"])
    assert _element(page, "table", "tab-bound").count("<tr>") == 1 + 4
    for key in ("stc", "stc-stress"):
        assert _element(page, "table", f"tab-{key}").count("<tr>") == 1 + 5  # header + the five sets
    landing = _element(page, "section", "landing")
    assert f"Held-out problem {r['landing']['index']} of seed 2" in landing


def test_the_problem_a_sample_poses_has_no_roll_rate():
    """A network leaves ~1e-3 rad/s of roll rate at node 0, which no thrust can remove: kept, it
    made all 50 paper-protocol problems infeasible (each stalled 50 SCvx iterations)."""
    from trajdiffuser.evaluate.paper import WIDEST_BOUNDS, problem_from_sample
    from trajdiffuser.problem import sample_problem

    p = sample_problem(0, 1)
    z = np.zeros((17, p.K))
    z[:, 0] = [*p.r0, *p.v0, *(1.01 * np.asarray(p.q0)), 1e-3, *p.omega0[1:], p.m_wet, 5.0, 0.0, 0.0]
    assert p.replace(omega0=(1e-3, *p.omega0[1:])).infeasibility_reason() is not None
    posed = problem_from_sample(z)
    assert posed.omega0 == (0.0, *p.omega0[1:]) and posed.infeasibility_reason() is None
    assert np.linalg.norm(posed.q0) == pytest.approx(1.0)
    assert posed.T_max == WIDEST_BOUNDS["T_max"] and posed.delta_max_deg == WIDEST_BOUNDS["delta_max_deg"]


def _known_thrust_pair() -> tuple[np.ndarray, np.ndarray]:
    """A trajectory at problem 1 of seed 0's initial state flying T = (3, 4, 0) (|T| 5) and its
    'optimum' flying (6, 8, 0) (|T| 10): MSE Tz 9, Tx 16, Ty 0."""
    from trajdiffuser.problem import sample_problem

    p = sample_problem(0, 1)
    z = np.zeros((17, p.K))
    z[:14, :] = np.array([*p.r0, *p.v0, *p.q0, 0.0, *p.omega0[1:], p.m_wet])[:, None]
    z[14:17, :] = np.array([3.0, 4.0, 0.0])[:, None]
    optimum = z.copy()
    optimum[14:17, :] = np.array([6.0, 8.0, 0.0])[:, None]
    return z, optimum


def test_the_thrust_and_time_beside_the_mse_are_those_of_the_sample_and_its_optimum(monkeypatch):
    """Known arrays through degree_of_optimality: samples flying |T| = 5 = |(3, 4, 0)| at t_f 4
    and 3, their optimum |T| = 10 = |(6, 8, 0)| at t_f 2. Each figure is checked exactly, so
    rows, sides and the ratio's direction cannot be swapped unseen."""
    from types import SimpleNamespace

    from trajdiffuser.evaluate import paper

    z, optimum = _known_thrust_pair()
    drawn = SimpleNamespace(z=np.stack([z, z]), t_f=np.array([4.0, 3.0]), sampler="ddim", steps=20, spacing=1.5,
                            guidance=0.0, guidance_below=None)
    model = SimpleNamespace(sample=lambda *args, **kwargs: drawn)
    monkeypatch.setattr(paper, "solve", lambda problem, warm_start=None: SimpleNamespace(
        status="converged", converged=True, trajectory=SimpleNamespace(z=optimum), t_f=2.0))
    r = paper.degree_of_optimality(model, n=2)
    assert r["n_converged"] == 2
    assert (r["table"]["Tz"]["mse"], r["table"]["Tx"]["mse"], r["table"]["Ty"]["mse"]) == (9.0, 16.0, 0.0)
    assert r["thrust_and_time"] == {"thrust_norm_sample_mean": 5.0, "thrust_norm_optimum_mean": 10.0,
                                    "thrust_norm_mse": 25.0, "t_f_sample_mean": 3.5, "t_f_optimum_mean": 2.0,
                                    "t_f_ratio_median": 1.75}
    monkeypatch.setattr(paper, "solve", lambda problem, warm_start=None: SimpleNamespace(
        status="max_iterations", converged=False, trajectory=None, t_f=float("nan")))
    assert paper.degree_of_optimality(model, n=2)["thrust_and_time"] is None  # nothing re-converged


def test_evaluate_optimality_cli(capsys):
    assert main(["evaluate", "optimality", "--n", "2", "--protocol", "paper-vehicle", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert "widest-bound vehicle" in r["protocol"] and r["n_samples"] == 2
    assert set(r["table"]) == {"M", "Z", "X", "Y", "Vz", "Vx", "Vy", "q0", "q1", "q2", "q3", "wx", "wy", "Tz", "Tx", "Ty"}
    assert main(["evaluate", "optimality", "--project", "2"]) == 2
    assert "--protocol conditional" in capsys.readouterr().err


def test_a_two_stage_draw_poses_the_problem_with_ddim_and_draws_the_trajectory_for_it():
    """The paper's protocol with another sampler: the DDIM sample's node 0 poses the problem,
    and the trajectory whose MSE counts is the distilled sampler's for that problem."""
    from trajdiffuser.diffusion import TrajDiffuser
    from trajdiffuser.evaluate.paper import _redrawn, problem_from_sample

    model = TrajDiffuser.load()
    drawn = model.sample(None, n=2, seed=3)
    cases = _redrawn(model, [(None, z, t) for z, t in zip(drawn.z, drawn.t_f)], "distilled", None, 3)
    for i, ((problem, z, t_f), z_ddim) in enumerate(zip(cases, drawn.z)):
        assert problem == problem_from_sample(z_ddim)
        state0 = np.array([*problem.r0, *problem.v0, *problem.q0, *problem.omega0, problem.m_wet])
        np.testing.assert_allclose(z[:14, 0], state0, atol=1e-5)  # drawn for the posed problem
        np.testing.assert_allclose(z, model.sample(problem, n=1, sampler="distilled", seed=3 + i).z[0])
        assert not np.allclose(z, z_ddim) and t_f > 0


def test_the_data_protocol_puts_the_optimizers_solutions_in_the_samples_place(monkeypatch):
    """--protocol paper-data: each problem of the seed is solved as `generate` solves it (the
    seed's own problems, the dataset's settings), and each solution is the 'sample' whose MSE to
    the widest-bound optimum counts. Known arrays: the data flies T = (3, 4, 0), the widest-bound
    optimum (6, 8, 0), so Tz / Tx MSE 9 / 16. Seed 11's problem 2 is infeasible."""
    from types import SimpleNamespace

    import trajdiffuser.optimizer as optimizer
    from trajdiffuser.dataset import GenerateConfig
    from trajdiffuser.evaluate import paper
    from trajdiffuser.problem import sample_problem

    z, optimum = _known_thrust_pair()
    seed, n = 11, 4
    cold, warm = [], []

    def fake_solve(problem, warm_start=None, settings=None):
        if warm_start is None:  # the data's solve
            cold.append((problem, settings))
            ok = problem.infeasibility_reason() is None
            return SimpleNamespace(status="converged" if ok else "infeasible", converged=ok, iterations=3,
                                   t_f=3.0, trajectory=SimpleNamespace(z=z))
        warm.append(problem)
        np.testing.assert_array_equal(warm_start.z, z)  # warm-started from the data's solution
        return SimpleNamespace(status="converged", converged=True, iterations=2, t_f=2.0,
                               trajectory=SimpleNamespace(z=optimum))

    monkeypatch.setattr(paper, "solve", fake_solve)
    monkeypatch.setattr(optimizer, "solve", fake_solve)  # the route the dataset's records take
    r = paper.degree_of_optimality(None, n=n, seed=seed, data=True)
    assert [p.to_dict() for p, _ in cold] == [sample_problem(seed, i).to_dict() for i in range(n)]
    limit = GenerateConfig(n=1, seed=0, out="").time_limit_s
    assert all(settings.time_limit_s == limit for _, settings in cold)
    assert r["data"] == {"root_seed": seed, "n_problems": n, "statuses": {"converged": 3, "infeasible": 1}}
    assert len(warm) == r["n_samples"] == r["n_converged"] == 3 and r["statuses"] == {"converged": 3}
    assert all(p.T_max == paper.WIDEST_BOUNDS["T_max"] for p in warm)
    assert "data itself" in r["protocol"] and r["sample_plan"] is None and r["sampler"] is None
    assert (r["table"]["Tz"]["mse"], r["table"]["Tx"]["mse"], r["table"]["Ty"]["mse"]) == (9.0, 16.0, 0.0)
    assert r["thrust_and_time"]["t_f_ratio_median"] == 1.5
    for wrong in ({"vehicle": True}, {"steps": 5}, {"guidance_below": 100}, {"sampler": "distilled"},
                  {"project": 2}):
        with pytest.raises(UserError, match="paper"):
            paper.degree_of_optimality(None, n=n, data=True, **wrong)
    with pytest.raises(UserError, match="no model"):
        paper.degree_of_optimality(object(), n=n, data=True)


def test_evaluate_optimality_paper_data_cli(capsys):
    assert main(["evaluate", "optimality", "--protocol", "paper-data", "--n", "2", "--seed", "20261399",
                 "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert "data itself" in r["protocol"] and 1 <= r["n_converged"] <= r["n_samples"] <= 2
    assert r["data"]["root_seed"] == 20261399 and sum(r["data"]["statuses"].values()) == 2
    for wrong in (["--sampler", "distilled"], ["--steps", "5"], ["--guidance-below", "100"],
                  ["--model", "src/trajdiffuser/models/default"]):
        assert main(["evaluate", "optimality", "--protocol", "paper-data", *wrong]) == 2, wrong
        err = capsys.readouterr().err
        assert "paper-data" in err and len(err.strip().splitlines()) == 1, wrong
    # bounded as a draw is (no list of a billion tasks); held-out problems only where they are posed
    for argv in (["--protocol", "paper-data", "--n", "100001"], ["--protocol", "paper", "--heldout-seed", "3"]):
        assert main(["evaluate", "optimality", *argv]) == 2, argv
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
