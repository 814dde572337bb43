"""C-TrajDiffuser in use: the drag model (simulation, store, training, loading), composition
specs, `--compose` / `--sampler` on the CLI and in land(), and `evaluate compose`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from trajdiffuser.compose import (ComposeError, ConstraintEnergy, ModelEnergy, Mixture, Negation, Product,
                                  SamplerSettings, build, describe, load_drag_model, parse_spec, sample_composed,
                                  stc_aoa)
from trajdiffuser.diffusion import TrajDiffuser
from trajdiffuser.dynamics import DragPD, simulate_drag_pd
from trajdiffuser.layout import GROUPS
from trajdiffuser.problem import StcAoa, sample_problem


@pytest.fixture(scope="module")
def model():
    """The shipped model whose image holds its states (the composition machinery's plain case;
    the tests below build the simulated-states partner from it, as the default is)."""
    from trajdiffuser.models import SHIPPED_DRAWN_MODEL

    return TrajDiffuser.load(SHIPPED_DRAWN_MODEL)


# ---------------------------------------------------------------------------------------
# the 3-DoF drag model
# ---------------------------------------------------------------------------------------

def test_drag_simulation_follows_the_papers_equations():
    r0, v0 = np.array([[3.0, 1.0, -1.5]]), np.array([[-0.8, 0.4, -0.3]])
    p = DragPD()
    r, v, T = simulate_drag_pd(r0, v0, p)
    dt = p.t_f / (p.K - 1)
    assert r.shape == v.shape == T.shape == (1, 3, p.K)
    np.testing.assert_array_equal(r[:, :, 0], r0)
    np.testing.assert_array_equal(v[:, :, 0], v0)
    k = 7  # any node: PD command, semi-implicit Euler with quadratic drag
    np.testing.assert_allclose(T[0, :, k], p.K_p * (0 - r[0, :, k]) + p.K_d * (np.array(p.v_target) - v[0, :, k]))
    drag = p.C_d * np.linalg.norm(v[0, :, k]) * v[0, :, k]
    np.testing.assert_allclose(v[0, :, k + 1], v[0, :, k] + dt * (np.array(p.g) + T[0, :, k] - drag))
    np.testing.assert_allclose(r[0, :, k + 1], r[0, :, k] + dt * v[0, :, k + 1])


def test_drag_slows_the_vehicle_down():
    rng = np.random.default_rng(0)
    r0 = np.c_[rng.uniform(1, 4, 64), rng.uniform(-2, 2, (64, 2))]
    v0 = np.c_[rng.uniform(-1, -0.5, 64), rng.uniform(-0.5, -0.2, (64, 2))]
    _, v_drag, _ = simulate_drag_pd(r0, v0, DragPD(C_d=0.1))
    _, v_free, _ = simulate_drag_pd(r0, v0, DragPD(C_d=0.0))
    speed = lambda v: np.linalg.norm(v, axis=1).max(axis=1)  # noqa: E731
    assert np.all(speed(v_drag) <= speed(v_free) + 1e-12)
    assert np.mean(speed(v_drag)) < np.mean(speed(v_free))
    with pytest.raises(ValueError, match="C_d"):
        DragPD(C_d=-1)


@pytest.fixture(scope="module")
def drag_store(tmp_path_factory):
    from trajdiffuser.dataset import GenerateConfig, TrajectoryStore, generate

    out = tmp_path_factory.mktemp("drag") / "data"
    generate(GenerateConfig(n=24, seed=5, out=out, workers=1, dynamics="drag3dof"))
    return TrajectoryStore.open(out)


def test_drag_store_holds_the_rows_the_model_defines(drag_store):
    rec = drag_store.read(fields=["index", "problem", "z", "t_f"])
    assert len(rec["index"]) == 24 and drag_store.meta["dynamics"] == "drag3dof"
    assert drag_store.meta["rows"] == ["r", "v", "T"]
    z = rec["z"]
    defined = np.zeros(17, bool)
    for g in ("r", "v", "T"):
        defined[GROUPS[g]] = True
    assert np.all(np.isfinite(z[:, defined])) and np.all(np.isnan(z[:, ~defined]))
    np.testing.assert_array_equal(rec["t_f"], 3.0)
    problem = sample_problem(5, 3)  # record 3 starts where problem 3 of seed 5 does
    r, v, T = simulate_drag_pd(np.array([problem.r0]), np.array([problem.v0]))
    np.testing.assert_array_equal(z[3, GROUPS["r"]], r[0])
    np.testing.assert_array_equal(z[3, GROUPS["T"]], T[0])


@pytest.mark.slow
def test_data_plot_draws_a_drag_store(drag_store, tmp_path):
    from trajdiffuser.cli import main

    out = tmp_path / "drag.png"
    assert main(["data", "plot", str(drag_store.path), "--out", str(out), "--n", "5"]) == 0
    assert out.stat().st_size > 10_000


def test_drag_store_refuses_to_resume_as_6dof(drag_store):
    from trajdiffuser.dataset import GenerateConfig, StoreError, generate

    with pytest.raises(StoreError, match="different"):
        generate(GenerateConfig(n=24, seed=5, out=drag_store.path, workers=1))
    with pytest.raises(StoreError, match="--stc-aoa"):
        GenerateConfig(n=1, seed=0, out="x", dynamics="drag3dof", stc_aoa=True)
    with pytest.raises(StoreError, match="allowed: 6dof, drag3dof"):
        GenerateConfig(n=1, seed=0, out="x", dynamics="4dof")


def test_a_partial_model_refuses_to_hold_t_f(drag_store, tmp_path):
    from trajdiffuser.diffusion.train import TrainConfig, Trainer
    from trajdiffuser.errors import UserError

    with pytest.raises(UserError, match="partial model draws no t_f"):
        Trainer(TrainConfig(data=str(drag_store.path), out=str(tmp_path / "m"), steps=3, batch=8,
                            net={"dims": [8, 16]}, t_f_held_below=400))


@pytest.fixture(scope="module")
def drag_model_dir(drag_store, tmp_path_factory):
    from trajdiffuser.diffusion.train import TrainConfig, Trainer

    out = tmp_path_factory.mktemp("drag_model") / "m"
    Trainer(TrainConfig(data=str(drag_store.path), out=str(out), steps=3, batch=8, eval_every=3,
                        net={"dims": [8, 16]})).run()
    return out


def test_drag_model_reads_only_its_rows(drag_model_dir, model):
    drag = load_drag_model(drag_model_dir, model)
    rows = list(drag.config.rows)
    assert rows == list(range(0, 6)) + [14, 15, 16]
    np.testing.assert_array_equal(drag.scaler.center, model.scaler.center)  # the partner's scaled space
    x = torch.randn(4, 18, model.K)
    eps = ModelEnergy(drag, drag.condition(None, 4)).eps(x, torch.full((4,), 300))
    others = [i for i in range(18) if i not in rows]
    assert torch.all(eps[:, others] == 0) and torch.any(eps[:, rows] != 0)
    meta = json.loads((drag_model_dir / "model.json").read_text())
    assert meta["dataset"]["dynamics"] == "drag3dof" and meta["net"]["rows"] == rows


def test_load_drag_model_refuses_what_cannot_compose(drag_model_dir, model, tmp_path):
    from trajdiffuser.diffusion.checkpoint import ModelError, load_model, save_model

    with pytest.raises(ModelError, match="not a drag model"):
        load_drag_model(_shipped_dir(), model)
    drag = load_model(drag_model_dir)
    other = type(model.scaler)(**{**model.scaler.__dict__, "center": model.scaler.center + 1.0})
    save_model(tmp_path / "shifted", drag.net, other, {})
    with pytest.raises(ModelError, match="another model's scaled space"):
        load_drag_model(tmp_path / "shifted", model)


def _simulated_partner(model):
    """A problem, its solution, and `model`'s network in a scaled space whose states are
    simulated from the thrust (fitted on that one solution)."""
    from trajdiffuser.diffusion.model import TrajDiffuser as Model
    from trajdiffuser.optimizer import solve
    from trajdiffuser.torch_dynamics import Dynamics6DoF

    problem = sample_problem(2, 1)
    solution = solve(problem)
    sim_scaler = model.scaler.__class__(model.scaler.center, model.scaler.scale, model.scaler.limit_center,
                                        model.scaler.limit_scale, model.scaler.lo, model.scaler.hi)
    sim_scaler = sim_scaler.with_simulated_states(solution.trajectory.z[None], np.array([solution.t_f]),
                                                  Dynamics6DoF(problem).constants().numpy())
    return problem, solution, sim_scaler, Model(model.net, sim_scaler, model.schedule)


def test_a_drag_model_is_read_through_physical_units_beside_simulated_states(drag_model_dir, model):
    """Beside a model whose image holds no states (simulated from the thrust), the drag model
    reads the decoded sample in its own scaled space: its energy is its network's on that
    image, and its gradient reaches the thrust through the simulation."""
    from trajdiffuser.compose.drag import drag_energy

    problem, solution, sim_scaler, partner = _simulated_partner(model)
    drag = load_drag_model(drag_model_dir, partner)  # another scaled space, accepted: read through units
    x = sim_scaler.encode(solution.trajectory.z[None], np.array([solution.t_f])).repeat(2, 1, 1)
    x[1, 14:17] += 0.1
    t = torch.full((2,), 50)
    energy = drag_energy(drag, partner, 2)
    seen = drag.scaler.encode(*sim_scaler.decode(x))
    expected = ModelEnergy(drag, drag.condition(None, 2)).energy(seen, t)
    torch.testing.assert_close(energy.energy(x, t), expected, rtol=1e-4, atol=1e-5)
    eps = energy.eps(x, t)
    assert torch.all(eps[:, 14:17].abs().sum(dim=(1, 2)) > 0)  # the thrust, through the simulation
    # beside a model that holds its states it reads the image itself, as before
    assert drag_energy(drag, model, 2).view is None and energy.view is not None


def test_constraints_beside_simulated_states_read_the_models_x0_estimate(model):
    """For a model whose states are simulated from its thrust, a spec's constraint leaf is read
    at the model's x_0 estimate of x_t, weighted by alpha_bar_t (compose.OnEstimate); beside
    a model that holds its states, at x_t itself, as the paper writes it."""
    from trajdiffuser.compose import ConstraintEnergy, OnEstimate, build, stc_aoa
    from trajdiffuser.diffusion.representation import N_CHANNELS

    problem, _, sim_scaler, partner = _simulated_partner(model)
    product = build(parse_spec("product:stc_aoa"), partner, problem, 2).energy
    leaf = product.terms[1]
    assert isinstance(leaf, OnEstimate) and isinstance(build(parse_spec("product:stc_aoa"), model, problem, 2)
                                                       .energy.terms[1], ConstraintEnergy)
    x = torch.randn(2, N_CHANNELS, partner.K, generator=torch.Generator().manual_seed(4))
    t = torch.tensor([700, 30])
    me = ModelEnergy(partner, partner.condition(problem, 2))  # build's guidance: 0
    ab = 1 - model.schedule.sigma[t] ** 2
    x0 = sim_scaler.clip_x0()((x - (1 - ab).sqrt().view(-1, 1, 1) * me.eps(x, t)) / ab.sqrt().view(-1, 1, 1))
    direct = ConstraintEnergy(stc_aoa(), sim_scaler, lam=10.0)
    torch.testing.assert_close(leaf.energy(x, t), ab * direct.energy(x0, t), rtol=1e-4, atol=1e-6)
    assert not torch.allclose(leaf.energy(x, t), direct.energy(x, t))


def test_a_constraint_read_at_the_estimate_has_its_gradient_capped_per_sample(model):
    """OnEstimate's gradient is capped at an RMS of `cap` for each sample (the simulation of the
    thrust made it large enough to throw samples off); below the cap, and in the energy, it is
    unchanged."""
    from trajdiffuser.compose import ConstraintEnergy, OnEstimate, stc_aoa
    from trajdiffuser.compose.energy import ESTIMATE_GRADIENT_CAP
    from trajdiffuser.diffusion.representation import N_CHANNELS

    problem, _, sim_scaler, partner = _simulated_partner(model)
    me = ModelEnergy(partner, partner.condition(problem, 3))
    term = ConstraintEnergy(stc_aoa(alpha_max_deg=1.0), sim_scaler, lam=1e4)  # a violated, steep constraint
    x = torch.randn(3, N_CHANNELS, partner.K, generator=torch.Generator().manual_seed(5))
    t = torch.tensor([600, 200, 20])
    free, capped = OnEstimate(term, me, sim_scaler.clip_x0(), cap=None), OnEstimate(term, me, sim_scaler.clip_x0())
    assert capped.cap == ESTIMATE_GRADIENT_CAP
    e_free, g_free = free.energy_and_eps(x, t)
    e_cap, g_cap = capped.energy_and_eps(x, t)
    torch.testing.assert_close(e_cap, e_free)  # the energy is the same
    rms = lambda g: g.flatten(1).pow(2).mean(dim=1).sqrt()  # noqa: E731
    assert torch.all(rms(g_free) > ESTIMATE_GRADIENT_CAP)  # the test's gradient needs the cap
    torch.testing.assert_close(rms(g_cap), torch.full((3,), ESTIMATE_GRADIENT_CAP), rtol=1e-5, atol=0)
    cosine = (g_cap * g_free).flatten(1).sum(1) / (rms(g_cap) * rms(g_free) * g_cap[0].numel())
    torch.testing.assert_close(cosine, torch.ones(3), rtol=1e-5, atol=1e-5)  # scaled, not turned
    gentle = OnEstimate(term, me, sim_scaler.clip_x0(), cap=1e9)
    torch.testing.assert_close(gentle.energy_and_eps(x, t)[1], g_free)  # below the cap: as it was
    with pytest.raises(ValueError, match="cap"):
        OnEstimate(term, me, cap=0.0)


def _shipped_dir():
    from trajdiffuser.diffusion.checkpoint import SHIPPED_MODEL

    return SHIPPED_MODEL


# ---------------------------------------------------------------------------------------
# composition specs
# ---------------------------------------------------------------------------------------

def test_shorthands_parse_to_the_papers_compositions():
    assert parse_spec("product:stc_aoa") == {"op": "product", "terms": [{"energy": "model"}, {"energy": "stc_aoa"}]}
    neg = parse_spec("negation:stc_aoa")
    assert neg["alpha0"] == 1.3 and neg["alpha1"] == 0.3
    assert describe(neg) == "negation(1.3*model, 0.3*stc_aoa)"
    assert [t["energy"] for t in parse_spec("product:stc_aoa,drag")["terms"]] == ["model", "stc_aoa", "drag"]


@pytest.mark.parametrize("text, message", [
    ("product:foo", "term 'foo' is not known"),
    ("sum:stc_aoa", "is not known"),
    ("negation:stc_aoa,gimbal", "exactly one term"),
    ("nofile.json", "no such spec file"),
])
def test_bad_shorthands_name_what_is_allowed(text, message):
    with pytest.raises(ComposeError, match=message):
        parse_spec(text)


def test_spec_files_json_and_toml(tmp_path, model):
    toml = tmp_path / "c.toml"
    toml.write_text('[compose]\nop = "product"\n[[compose.terms]]\nenergy = "model"\n'
                    '[[compose.terms]]\nenergy = "glideslope"\ngamma_deg = 20\nweight = 2.0\n')
    energy = build(parse_spec(str(toml)), model, None, 2).energy
    assert isinstance(energy, Product) and energy.weights.tolist() == [1.0, 2.0]
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"op": "mixture", "weights": [3, 1], "terms": [
        {"energy": "model"}, {"op": "negation", "terms": [{"energy": "model"}, {"energy": "stc_aoa"}]}]}))
    energy = build(parse_spec(str(js)), model, None, 2).energy
    assert isinstance(energy, Mixture) and isinstance(energy.terms[1], Negation)
    assert energy.terms[1].e1.negate and energy.terms[1].e1.cap == 0.5  # satisfied amount, capped
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ComposeError, match="not valid JSON"):
        parse_spec(str(tmp_path / "bad.json"))


@pytest.mark.parametrize("spec, message", [
    ({"op": "product", "terms": []}, r"compose.terms: must be a non-empty list"),
    ({"op": "negation", "terms": [{"energy": "model"}]}, "exactly 2 terms"),
    ({"energy": "stc_aoa", "lam": -1}, r"compose.lam: must be >= 0"),
    ({"energy": "stc_aoa", "V_alpha": "fast"}, "must be a finite number"),
    ({"energy": "stc_aoa", "speed": 1}, r"unknown field\(s\) speed"),
    ({"energy": "glideslope"}, r"gamma_deg: required"),
    ({"op": "product", "terms": [{"energy": "model"}, {"energy": "warp"}]}, r"terms\[1\].energy: 'warp' is not known"),
    ({"energy": "gimbal", "delta_max_deg": 120}, "must be <= 90"),
    ({"energy": "dynamics", "substeps": 0}, r"substeps: must be an integer in \[1, 20\]"),
    ({"energy": "dynamics", "tol": -1e-3}, r"tol: must be >= 0"),
])
def test_bad_specs_name_the_field(spec, message, model):
    with pytest.raises(ComposeError, match=message):
        build(spec, model, None, 2)


def test_constraint_leaves_take_their_bounds_from_the_problem(model):
    problem = sample_problem(2, 0).replace(stc_aoa=StcAoa(V_alpha=1.7, alpha_max_deg=15.0))
    energy = build(parse_spec("product:stc_aoa,thrust_bounds"), model, problem, 2).energy
    stc_term, thrust_term = energy.terms[1], energy.terms[2]
    z = torch.zeros(1, 17, model.K)
    z[:, 3] = 1.69  # just below the problem's trigger speed (1.7): satisfied
    assert float(stc_term.g(z, torch.ones(1)).max()) <= 0
    z[:, 14] = problem.T_max * 1.01
    assert float(thrust_term.g(z, torch.ones(1)).max()) > 0
    assert isinstance(stc_term, ConstraintEnergy) and not stc_term.negate


def test_negated_constraint_cap_bounds_the_satisfied_amount(model):
    x = torch.zeros(3, 18, model.K)
    raw = ConstraintEnergy(stc_aoa(), model.scaler, negate=True)
    capped = ConstraintEnergy(stc_aoa(), model.scaler, negate=True, cap=0.5)
    t = torch.zeros(3, dtype=torch.long)
    assert torch.all(capped(x, t) <= 10.0 * 0.5**2 * model.K + 1e-9)
    assert torch.all(capped(x, t) <= raw(x, t))


def test_dynamics_energy_matches_the_optimizers_propagation(model):
    from trajdiffuser.compose import Dynamics6DoF, interval_defects
    from trajdiffuser.dynamics import Vehicle
    from trajdiffuser.optimizer import solve
    from trajdiffuser.optimizer.discretize import propagate_intervals

    problem = sample_problem(2, 1)
    solution = solve(problem)
    assert solution.converged
    z = solution.trajectory.z + 0.05 * np.random.default_rng(0).standard_normal(solution.trajectory.z.shape)
    t_f = solution.t_f * 1.1
    expected = z[:14, 1:].T - propagate_intervals(z[:14], z[14:], t_f, Vehicle.from_problem(problem), 3)
    got = interval_defects(torch.tensor(z)[None], torch.tensor([t_f], dtype=torch.float64), Dynamics6DoF(problem), 3)
    np.testing.assert_allclose(got[0].numpy().T, expected, rtol=0, atol=1e-12)


def test_dynamics_energy_is_small_on_optimal_trajectories_and_its_gradient_repairs(model):
    problem = sample_problem(2, 1)
    term = build(parse_spec("product:dynamics"), model, problem, 1).energy.terms[1]
    from trajdiffuser.optimizer import solve

    solution = solve(problem)
    x = model.scaler.encode(solution.trajectory.z[None], np.array([solution.t_f])).double()
    t = torch.zeros(1, dtype=torch.long)
    noisy = x + 0.05 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0), dtype=x.dtype)
    e0, grad = term.energy_and_eps(noisy, t)
    # optimal: only float32 scaling and 2-substep RK4 error left, 1e-5 of a 5 % perturbation's
    assert float(term(x, t)) < 1e-5 * float(e0)
    assert float(term(noisy - 1e-3 * grad / grad.norm(), t)) < float(e0)  # downhill = more consistent


# ---------------------------------------------------------------------------------------
# sampling a composition, the CLI and land()
# ---------------------------------------------------------------------------------------

def test_composed_sampling_is_deterministic_and_inpainted(model):
    problem = sample_problem(2, 1)
    energy = build(parse_spec("negation:stc_aoa"), model, problem, 3).energy
    a = sample_composed(model, energy, problem, 3, SamplerSettings("mala", steps=5, mcmc_steps=2), seed=4)
    b = sample_composed(model, energy, problem, 3, SamplerSettings("mala", steps=5, mcmc_steps=2), seed=4)
    np.testing.assert_array_equal(a.z, b.z)
    np.testing.assert_array_equal(a.z[:, :14, 0], np.repeat(np.array(problem.x0)[None], 3, axis=0))
    assert 0 <= a.stats["mean_accept"] <= 1 and len(a.stats["accept_per_sample"]) == 3


def test_negation_reduces_stc_violation_where_the_model_violates(model):
    """At a trigger speed the model often exceeds (1.5), the negated STC energy removes most
    violations from the same x_T (the paper's experiment, 20 samples)."""
    from trajdiffuser.evaluate.compose import stc_specs, stc_violated

    stc = StcAoa(V_alpha=1.5)
    settings = SamplerSettings("reverse", steps=10)
    alone = sample_composed(model, build({"energy": "model"}, model, None, 20).energy, None, 20, settings, seed=0)
    neg = sample_composed(model, build(stc_specs(stc)["negation"], model, None, 20).energy, None, 20, settings, seed=0)
    assert stc_violated(alone.z, stc).mean() > 0.03
    assert stc_violated(neg.z, stc).mean() < 0.5 * stc_violated(alone.z, stc).mean()


def test_cli_sample_with_compose_and_mcmc(tmp_path, capsys):
    from trajdiffuser.cli import main

    out = tmp_path / "s.npz"
    assert main(["sample", "--n", "3", "--steps", "4", "--compose", "negation:stc_aoa", "--sampler", "mala",
                 "--mcmc-steps", "2", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["compose"] == "negation(1.3*model, 0.3*stc_aoa)" and report["sampler"] == "mala"
    assert 0 <= report["mcmc"]["mean_accept"] <= 1
    assert np.load(out)["z"].shape == (3, 17, 20)
    assert main(["sample", "--n", "2", "--compose", "product:warp", "--out", str(tmp_path / "t.npz")]) == 2
    assert "term 'warp' is not known" in capsys.readouterr().err


def test_land_with_a_composed_warm_start(tmp_path, capsys):
    from trajdiffuser.cli import main

    problem = sample_problem(2, 4).replace(stc_aoa=StcAoa())
    path = tmp_path / "p.json"
    path.write_text(json.dumps(problem.to_dict()))
    rc = main(["land", str(path), "--samples", "3", "--steps", "5", "--compose", "product:stc_aoa",
               "--out", str(tmp_path / "out"), "--json"])
    s = json.loads(capsys.readouterr().out)
    assert rc in (0, 1) and s["samples"] == 3 and "stc_aoa" in s["out_of_distribution_fields"]
    if s["converged"]:
        assert s["check"]["passed"]


# ---------------------------------------------------------------------------------------
# `evaluate compose --budget small`, run once for the module; one test per experiment
# ---------------------------------------------------------------------------------------

STC_SETS = ["alone", "product", "negation", "product_mcmc", "negation_mcmc"]


@pytest.fixture(scope="module")
def compose_report(tmp_path_factory, model, drag_model_dir, small_store):
    """(out dir, report) of one evaluate_compose run with the small budget and a drag model."""
    from trajdiffuser.evaluate.compose import evaluate_compose

    out = tmp_path_factory.mktemp("compose") / "out"
    drag = load_drag_model(drag_model_dir, model)
    return out, evaluate_compose(model, out, budget="small", data=small_store.path, drag_model=drag)


def _small_compose():
    from trajdiffuser.evaluate.compose import BUDGETS

    return BUDGETS["small"]


@pytest.mark.slow
def test_evaluate_compose_stc_violation(compose_report):
    from trajdiffuser.evaluate.compose import PAPER_STC_PERCENT, STRESS_V_ALPHA

    _, r = compose_report
    n = _small_compose()["n"]
    for key, V_alpha in (("stc", 2.0), ("stc_stress", STRESS_V_ALPHA)):
        s = r[key]
        assert s["n"] == n and s["seed"] == 0 and s["V_alpha"] == V_alpha and s["alpha_max_deg"] == 10.0
        assert list(s["rows"]) == STC_SETS
        for name, row in s["rows"].items():
            assert row["nodes"] == n * 20 and 0 <= row["violated_nodes"] <= row["nodes"], (key, name)
            assert 0 <= row["violation_percent"] <= 100
            assert row["violation_percent"] == pytest.approx(100 * row["violated_nodes"] / row["nodes"])
            assert row["paper_percent"] == PAPER_STC_PERCENT.get(name)
            assert row["wall_s"] > 0
            dyn = row["dynamics_violation"]
            assert 0 <= dyn["invalid"] <= n and (dyn["mean"] is None) == (dyn["invalid"] == n)
            if dyn["mean"] is not None:
                assert dyn["mean"] >= 0 and dyn["median"] >= 0
                assert row["dynamics_ratio_to_alone"] == pytest.approx(
                    dyn["mean"] / s["rows"]["alone"]["dynamics_violation"]["mean"])
            if name.endswith("_mcmc"):  # annealed MALA: a Metropolis acceptance rate
                assert 0 <= row["mean_accept"] <= 1 and row["sampling"]["sampler"] == "mala"
            else:
                assert row["mean_accept"] is None and row["sampling"]["sampler"] == "reverse"
        assert s["rows"]["alone"]["dynamics_ratio_to_alone"] == pytest.approx(1.0)
    assert r["stc"]["rows"]["alone"]["paper_percent"] == 15.8
    # TrajDiffuser alone draws the same samples for both trigger speeds (same seed, no STC term), and
    # a lower trigger speed triggers the constraint at a superset of the nodes
    alone, alone_stress = r["stc"]["rows"]["alone"], r["stc_stress"]["rows"]["alone"]
    assert alone_stress["dynamics_violation"] == alone["dynamics_violation"]
    assert alone_stress["violated_nodes"] >= alone["violated_nodes"]


@pytest.mark.slow
def test_evaluate_compose_stc_warm_starts(compose_report):
    from trajdiffuser.evaluate.compose import STRESS_V_ALPHA

    _, r = compose_report
    b = _small_compose()
    feasible = sum(sample_problem(2, i).infeasibility_reason() is None for i in range(b["warm_problems"]))
    for key, V_alpha in (("stc_warm_start", 2.0), ("stc_warm_start_stress", STRESS_V_ALPHA)):
        w = r[key]
        assert w["seed"] == 2 and w["V_alpha"] == V_alpha and w["samples"] == b["warm_samples"]
        assert w["n_problems"] == feasible >= 1
        assert list(w["summary"]) == ["cold", "uncomposed", "negation:stc_aoa", "product:stc_aoa"]
        assert set(w["paired_iterations_median"]) == set(w["summary"])
        for kind, v in w["summary"].items():
            assert v["n"] == w["n_problems"] and 0 <= v["converged"] <= v["n"], (key, kind)
            assert v["converged_rate"] == pytest.approx(v["converged"] / v["n"])
            assert v["wall_median_s"] > 0
            if v["converged"]:
                assert 1 <= v["iterations_median"] <= 50  # scvx.Settings.max_iterations; no fallback here
            else:
                assert v["iterations_median"] is None
        assert 0 <= w["n_paired"] <= min(v["converged"] for v in w["summary"].values())
        for kind, median in w["paired_iterations_median"].items():
            assert (median is None) == (w["n_paired"] == 0) and (median is None or 1 <= median <= 50), (key, kind)
        if w["summary"]["cold"]["converged"]:
            assert 0 <= w["triggered_fraction"] <= 1
        else:
            assert w["triggered_fraction"] is None


@pytest.mark.slow
def test_evaluate_compose_error_bound(compose_report, model, small_store):
    from trajdiffuser.evaluate.compose import error_bound

    _, r = compose_report
    bound = r["bound"]
    n = _small_compose()["n"]
    converged = len(small_store.read("converged", fields=["t_f"])["t_f"])
    assert bound["n_optimizer"] == min(n, converged) and bound["n_samples"] == n and bound["N"] == 2
    assert bound["d"] == 18 * model.K  # the scaled image: 17 rows and t_f, K nodes
    assert bound["trace_var_x0"] > 0 and bound["trace_var_q0"] > 0
    assert [row["T"] for row in bound["rows"]] == [200, 400, 600, 800]
    bounds = [row["bound"] for row in bound["rows"]]
    assert all(np.isfinite(bounds)) and bounds == sorted(bounds)  # more steps, more terms summed
    for row in bound["rows"]:
        assert 0 < row["bound_paper_d2"] < row["bound"]  # the paper's d = 2 is far below this image's size
        assert row["bound"] == pytest.approx(
            error_bound(bound["trace_var_x0"], bound["trace_var_q0"], bound["d"], row["T"]).sum())


@pytest.mark.slow
def test_evaluate_compose_drag(compose_report):
    _, r = compose_report
    d = r["drag"]
    assert d["n"] == _small_compose()["n"] and d["seed"] == 0
    keys = {"max_horizontal_distance", "horizontal_path_length", "max_speed", "max_horizontal_speed"}
    for name in ("alone", "product_drag"):
        m = d[name]["metrics"]
        assert set(m) == keys and all(0 < v < math.inf for v in m.values()), name
        assert m["max_horizontal_speed"] <= m["max_speed"]  # a part of the velocity is no faster than all of it
        assert d[name]["wall_s"] > 0 and not any(k.startswith("_") for k in d[name])  # arrays left out
    assert set(d["relative_change"]) == keys
    for k, change in d["relative_change"].items():
        assert change == pytest.approx(d["product_drag"]["metrics"][k] / d["alone"]["metrics"][k] - 1)


@pytest.mark.slow
def test_evaluate_compose_targets_follow_their_values(compose_report):
    _, r = compose_report
    t, rows = r["targets"], r["stc"]["rows"]
    assert set(t) == {"product_mcmc_violation_le_1pct", "negation_violation_le_0.6pct", "dynamics_ratio_le_1.2",
                      "composed_fewer_iterations"}
    assert t["product_mcmc_violation_le_1pct"]["value"] == rows["product_mcmc"]["violation_percent"]
    assert t["product_mcmc_violation_le_1pct"]["met"] == (rows["product_mcmc"]["violation_percent"] <= 1.0)
    assert t["negation_violation_le_0.6pct"]["value"] == rows["negation"]["violation_percent"]
    assert t["negation_violation_le_0.6pct"]["met"] == (rows["negation"]["violation_percent"] <= 0.6)
    worst = max(rows[k]["dynamics_ratio_to_alone"] or math.inf for k in ("product", "negation", "product_mcmc"))
    assert t["dynamics_ratio_le_1.2"]["value"] == worst and t["dynamics_ratio_le_1.2"]["met"] == (worst <= 1.2)
    paired = r["stc_warm_start"]["paired_iterations_median"]
    value = t["composed_fewer_iterations"]["value"]
    composed = [paired[k] for k in ("negation:stc_aoa", "product:stc_aoa") if paired[k] is not None]
    assert value == {"composed": min(composed, default=None), "uncomposed": paired["uncomposed"]}
    assert t["composed_fewer_iterations"]["met"] == bool(composed and paired["uncomposed"] is not None
                                                         and min(composed) < paired["uncomposed"])


@pytest.mark.slow
def test_evaluate_compose_writes_its_report_and_figures(compose_report):
    out, r = compose_report
    from trajdiffuser.jsonio import dumps

    saved = json.loads((out / "compose.json").read_text())
    assert saved["budget"] == "small" and saved["wall_s"] == pytest.approx(r["wall_s"]) and r["wall_s"] > 0
    assert saved["targets"] == json.loads(dumps(r["targets"]))
    assert saved["stc"]["rows"]["negation"]["violated_nodes"] == r["stc"]["rows"]["negation"]["violated_nodes"]
    assert "_samples" not in saved["stc"] and "_samples" not in saved["stc_stress"]
    for name in ("stc_violation.png", "stc_violation_stress.png", "bound.png", "drag_positions.png",
                 "drag_velocity.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name


@pytest.mark.slow
def test_the_composition_benchmarks_measure_the_users_defaults(capsys):
    """`bench compose` samples as `sample --compose` does by reverse DDIM and by MALA (naming
    which one is the default for product and negation), and counts STC-violating nodes; `bench warmstart --stc-aoa --compose` lands STC problems plain
    and composed beside the cold start."""
    from trajdiffuser.cli import main
    from trajdiffuser.sampling_plan import COMPOSED_SAMPLER, MCMC_LEVELS, NEGATION_SAMPLER, REVERSE_STEPS

    assert main(["bench", "compose", "--n", "3", "--seed", "5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    sets = report["sets"]
    assert set(sets) == {"alone", "product", "negation", "product_mcmc", "negation_mcmc"}
    assert sets["product"]["sampling"]["steps"] == REVERSE_STEPS and sets["product_mcmc"]["sampling"]["steps"] == MCMC_LEVELS
    assert sets["product_mcmc"]["sampling"]["sampler"] == report["default_sampler"]["product"] == COMPOSED_SAMPLER
    assert sets["negation"]["sampling"]["sampler"] == report["default_sampler"]["negation"] == NEGATION_SAMPLER
    for row in sets.values():
        assert row["nodes"] == 3 * 20 and 0 <= row["violation_percent"] <= 100
    assert main(["bench", "warmstart", "--n", "2", "--seed", "3", "--stc-aoa", "--compose", "negation:stc_aoa",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["stc_aoa"] and report["compose"] and {"cold", "warm", "composed"} <= set(report)
    assert all("composed" in row for row in report["rows"])
