"""TrajDiffuser: schedule, energy gradient, training, sampling, inpainting, checkpoints."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from trajdiffuser.cli import main
from trajdiffuser.diffusion import ModelError, TrajDiffuser
from trajdiffuser.errors import UserError
from trajdiffuser.diffusion.networks import SMALL_BATCH, EnergyModel, NetConfig, cpu_kernels_for
from trajdiffuser.diffusion.representation import N_CHANNELS, TF_ROW, TrajectoryScaler, boundary_mask
from trajdiffuser.sampling_plan import ddim_timesteps
from trajdiffuser.diffusion.schedule import cosine_schedule
from trajdiffuser.diffusion.train import TrainConfig, Trainer
from trajdiffuser.problem import sample_problem

TINY_NET = {"dims": [8, 16, 16], "emb_dim": 16, "kernel": 3}


def _config(small_store, out, **kw) -> TrainConfig:
    base = dict(data=str(small_store.path), out=str(out), steps=30, batch=8, lr=3e-3, eval_every=10,
                checkpoint_every=10, val_every_index=4, net=TINY_NET)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def trained(small_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "m"
    trainer = Trainer(_config(small_store, out, steps=60))
    trainer.run()
    return out, trainer


def test_cosine_schedule_matches_the_paper():
    s = cosine_schedule(1000, 0.008)
    f = lambda t: math.cos((t / 1000 + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    for t in (1, 10, 500, 900):
        assert s.alpha_bar[t - 1].item() == pytest.approx(f(t) / f(0), rel=1e-5)
    assert torch.all(s.betas > 0) and torch.all(s.betas <= 0.999)
    assert s.alpha_bar[0] > 0.9999 and s.alpha_bar[-1] < 1e-6


@pytest.mark.parametrize("arch", ["unet1d", "unet2d"])
def test_eps_is_the_gradient_of_the_energy(arch):
    torch.manual_seed(0)
    cfg = NetConfig(arch, dims=(4, 8, 8) if arch == "unet1d" else (4, 8, 8, 8), emb_dim=8, kernel=3)
    net = EnergyModel(cfg).double()
    x = torch.randn(2, N_CHANNELS, 20, dtype=torch.float64)
    t, c = torch.tensor([5, 700]), torch.randn(2, 5, dtype=torch.float64)
    eps = net.eps(x, t, c)
    assert eps.shape == x.shape
    rng = np.random.default_rng(0)
    for _ in range(6):  # central differences of E along random coordinates
        b, i, k = rng.integers(2), rng.integers(N_CHANNELS), rng.integers(20)
        h = 1e-6
        xp, xm = x.clone(), x.clone()
        xp[b, i, k] += h
        xm[b, i, k] -= h
        fd = (net.energy(xp, t, c)[b] - net.energy(xm, t, c)[b]) / (2 * h)
        sigma = math.sqrt(1 - cosine_schedule(1000).alpha_bar[t[b]].item())  # eps = grad E / sigma_t
        assert eps[b, i, k].item() == pytest.approx(fd.item() / sigma, rel=1e-4, abs=1e-7)


def test_small_batches_run_without_onednn_to_the_same_eps():
    """Small CPU batches switch oneDNN off and run in one thread for speed: eps must not change
    beyond float round-off, and the global settings must be restored."""
    torch.manual_seed(0)
    net = EnergyModel(NetConfig("unet1d", **{**TINY_NET, "dims": tuple(TINY_NET["dims"])}))
    x = torch.randn(SMALL_BATCH + 4, N_CHANNELS, 20)
    t, c = torch.randint(0, 1000, (x.shape[0],)), torch.randn(x.shape[0], net.cfg.n_cond)
    was, threads = torch.backends.mkldnn.enabled, torch.get_num_threads()
    small = net.eps(x[:SMALL_BATCH], t[:SMALL_BATCH], c[:SMALL_BATCH])
    assert torch.backends.mkldnn.enabled == was and torch.get_num_threads() == threads
    large = net.eps(x, t, c)[:SMALL_BATCH]  # above the threshold: oneDNN as configured
    assert torch.allclose(small, large, rtol=1e-4, atol=1e-5)
    with cpu_kernels_for(x[:1]):
        assert not torch.backends.mkldnn.enabled and torch.get_num_threads() == 1
    with cpu_kernels_for(x):
        assert torch.backends.mkldnn.enabled == was
    with cpu_kernels_for(x[:1], rows=SMALL_BATCH + 1):  # what counts is the batch the network sees
        assert torch.backends.mkldnn.enabled == was
    assert EnergyModel.guided(1.0, c[:1]) and not EnergyModel.guided(0.0, c[:1])
    assert not EnergyModel.guided(1.0, torch.zeros_like(c[:1]))  # unconditional rows: one evaluation


def test_training_loss_falls(trained):
    _, trainer = trained
    hist = trainer.history
    assert len(hist) == 6
    assert hist[-1]["train_loss"] < 0.8 * hist[0]["train_loss"]
    assert hist[-1]["val_loss"] < hist[0]["val_loss"]
    assert (trained[0] / "loss.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_resume_is_exact(small_store, tmp_path):
    straight = Trainer(_config(small_store, tmp_path / "a", steps=20))
    straight.run()
    first = Trainer(_config(small_store, tmp_path / "b", steps=20))
    first.run(stop_after=10)  # as if killed after the checkpoint at step 10
    resumed = Trainer(_config(small_store, tmp_path / "b", steps=20), resume=True)
    assert resumed.step == 10
    resumed.run()
    for (name, a), b in zip(straight.net.state_dict().items(), resumed.net.state_dict().values()):
        assert torch.equal(a, b), name
    assert straight.history[-1] == {**resumed.history[-1], "wall_s": straight.history[-1]["wall_s"]}


def test_full_model_can_keep_another_models_scaler(small_store, trained, tmp_path):
    own = trained[1].scaler
    kept = Trainer(_config(small_store, tmp_path / "k", steps=1, scaler_from=str(trained[0]))).scaler
    np.testing.assert_array_equal(kept.center, own.center)
    np.testing.assert_array_equal(kept.scale, own.scale)
    from trajdiffuser.diffusion.checkpoint import SHIPPED_MODEL

    shipped = Trainer(_config(small_store, tmp_path / "s", steps=1, scaler_from=str(SHIPPED_MODEL))).scaler
    assert not np.allclose(shipped.center, own.center)  # not fitted on the tiny store


def test_refuses_to_overwrite_or_mix_runs(small_store, trained, tmp_path):
    from trajdiffuser.errors import UserError

    with pytest.raises(UserError, match="pass --resume"):
        Trainer(_config(small_store, trained[0]))


def test_sampling_shapes_and_determinism(trained):
    model = TrajDiffuser.load(trained[0])
    problem = sample_problem(3, 1)
    a = model.sample(problem, n=3, steps=5, seed=7)
    b = model.sample(problem, n=3, steps=5, seed=7)
    c = model.sample(problem, n=3, steps=5, seed=8)
    assert a.z.shape == (3, 17, 20) and a.t_f.shape == (3,)
    np.testing.assert_array_equal(a.z, b.z)
    np.testing.assert_array_equal(a.t_f, b.t_f)
    assert not np.array_equal(a.z, c.z)
    u = model.sample(None, n=2, steps=5, seed=7)  # unconditional, as in the paper
    assert u.z.shape == (2, 17, 20) and not u.conditional


# DDIM starts at step 950 of 1000 (leading spacing) from N(0, 1), ignoring the sqrt(alpha_bar_950)
# = 0.076 share of the data mean there: exact for centred data, as the robust-scaled trajectories
# are, so the DDIM cases use a small mean. Std tolerance: 20 uniform steps are measurably narrow
# (DDIM's discretization error); 50 steps and DDPM are within sampling noise.
@pytest.mark.parametrize("sampler, T, steps, mu, std_tol", [("ddpm", 200, None, 2.0, 0.03),
                                                           ("ddim", 1000, 50, 0.2, 0.03),
                                                           ("ddim", 1000, 20, 0.2, 0.05)])
def test_samplers_recover_a_gaussian(sampler, T, steps, mu, std_tol):
    """With the exact noise predictor of a Gaussian data distribution N(mu, s^2), both samplers
    must return samples with that mean and standard deviation."""
    from trajdiffuser.diffusion.samplers import EPS_SAMPLERS

    s = 0.5
    schedule = cosine_schedule(T)

    def eps_fn(x, t):
        ab = schedule.alpha_bar[t].view(-1, 1, 1)
        return (1 - ab).sqrt() * (x - ab.sqrt() * mu) / (ab * s**2 + 1 - ab)

    g = torch.Generator().manual_seed(0)
    x = torch.randn(4000, 1, 2, generator=g)
    out = EPS_SAMPLERS[sampler](eps_fn, x, schedule, ddim_timesteps(T, steps or T), generator=g)
    assert out.mean().item() == pytest.approx(mu, abs=0.03)
    assert out.std().item() == pytest.approx(s, abs=std_tol)


def test_vehicle_only_conditioning_draws_the_boundary_values(trained):
    from trajdiffuser.errors import UserError

    """boundary=False: the same noise and vehicle condition as the conditioned sample, no
    inpainting, so node 0 is drawn; with a problem of other limits the samples differ."""
    model = TrajDiffuser.load(trained[0])
    problem = sample_problem(3, 2)
    vehicle = model.sample(problem, n=2, steps=4, seed=0, boundary=False)
    assert not np.allclose(vehicle.z[:, :14, 0], problem.x0)
    other = problem.replace(T_max=problem.T_max + 2.0, delta_max_deg=85.0)
    assert not np.array_equal(model.sample(other, n=2, steps=4, seed=0, boundary=False).z, vehicle.z)
    for bad in (dict(project=1), dict(sampler="distilled")):
        with pytest.raises(UserError, match="boundary=False"):
            model.sample(problem, n=1, boundary=False, **bad)
    with pytest.raises(UserError, match="boundary=False"):
        model.sample(None, n=1, boundary=False)


def test_the_condition_carries_the_initial_state(trained):
    """A network made now takes the problem's initial state as a condition input (beside the
    limits), so that every node can follow it, not only node 0's neighbours; a vehicle-only
    draw (boundary=False) leaves it out, an unconditional one is all zeros; the network reads it."""
    from trajdiffuser.diffusion.representation import N_COND, N_COND_STATE

    model = TrajDiffuser.load(trained[0])
    assert model.config.cond_state and model.config.n_cond == N_COND + N_COND_STATE
    problem = sample_problem(3, 2)
    cond = model.condition(problem, 3)
    assert cond.shape == (3, N_COND + N_COND_STATE)
    scaled = (problem.x0 - model.scaler.center[:14, 0]) / model.scaler.scale[:14, 0]
    np.testing.assert_allclose(cond[0, N_COND:-1].numpy(), scaled, rtol=1e-5, atol=1e-6)
    assert cond[0, -1] == 1.0 and cond[0, N_COND - 1] == 1.0
    vehicle = model.condition(problem, 1, boundary=False)
    assert torch.equal(vehicle[0, :N_COND], cond[0, :N_COND]) and not vehicle[0, N_COND:].any()
    assert not model.condition(None, 2).any()
    other = problem.replace(r0=tuple(np.asarray(problem.r0) + 0.5))
    x, t = torch.randn(1, N_CHANNELS, 20, generator=torch.Generator().manual_seed(1)), torch.tensor([500])
    assert not torch.allclose(model.net.eps(x, t, cond[:1]), model.net.eps(x, t, model.condition(other, 1)))


def test_a_checkpoint_without_the_state_condition_still_loads(trained, tmp_path):
    """Models made before the initial state entered the condition (the shipped drag model) keep
    their 5-entry condition."""
    import shutil

    from trajdiffuser.diffusion.checkpoint import save_model
    from trajdiffuser.diffusion.representation import N_COND

    model = TrajDiffuser.load(trained[0])
    cfg = NetConfig.from_dict({k: v for k, v in model.config.to_dict().items() if k != "cond_state"})
    assert not cfg.cond_state and cfg.n_cond == N_COND
    old = EnergyModel(cfg)
    save_model(tmp_path / "old", old, model.scaler, {})
    loaded = TrajDiffuser.load(tmp_path / "old")
    assert loaded.condition(sample_problem(3, 2), 2).shape == (2, N_COND)
    assert loaded.sample(sample_problem(3, 2), n=2, steps=2).z.shape == (2, 17, 20)
    shutil.rmtree(tmp_path / "old")


def test_inpainting_is_exact(trained):
    model = TrajDiffuser.load(trained[0])
    problem = sample_problem(3, 2)
    seen = []
    mask, values = model.scaler.boundary([problem])
    model.sample(problem, n=2, steps=4, seed=0)  # the physical result:
    r = model.sample(problem, n=2, steps=4, seed=0)
    np.testing.assert_array_equal(r.z[:, :14, 0], np.broadcast_to(problem.x0, (2, 14)))
    np.testing.assert_array_equal(r.z[:, 0:3, -1], 0.0)
    np.testing.assert_array_equal(r.z[:, 3:6, -1], np.broadcast_to(problem.v_f, (2, 3)))
    np.testing.assert_array_equal(r.z[:, 6:10, -1], np.broadcast_to((1.0, 0, 0, 0), (2, 4)))
    # and in the scaled space after every reverse step
    from trajdiffuser.diffusion.samplers import sample_ddim

    x = torch.randn(2, N_CHANNELS, 20, generator=torch.Generator().manual_seed(0))
    sample_ddim(model.eps_fn(model.condition(problem, 2)), x, model.schedule, ddim_timesteps(model.schedule.T, 4),
                inpaint=model.inpainter(problem, 2), callback=lambda i, xt: seen.append(xt.clone()))
    assert len(seen) == 4
    for xt in seen:
        assert torch.equal(xt[:, mask], values.expand(2, -1, -1)[:, mask])


def test_ddim_timesteps():
    assert ddim_timesteps(1000, 20)[0] == 950 and ddim_timesteps(1000, 20)[-1] == 0
    assert len(ddim_timesteps(1000, 20)) == 20 and ddim_timesteps(1000, 1000) == list(range(999, -1, -1))
    # power spacing: t_i = T (i / steps)^p, denser at low noise
    assert ddim_timesteps(1000, 4, 2.0) == [562, 250, 62, 0]
    assert ddim_timesteps(1000, 10, 1.5)[:3] == [854, 716, 586] and ddim_timesteps(1000, 10, 1.5)[-2:] == [32, 0]
    for steps in (2, 10, 50, 300, 999, 1000):  # strictly decreasing, as many as asked, within the schedule
        ts = ddim_timesteps(1000, steps, 3.0)
        assert len(ts) == steps and all(a > b for a, b in zip(ts, ts[1:])) and ts[0] <= 999 and ts[-1] == 0
    assert ddim_timesteps(1000, 1000, 3.0) == list(range(999, -1, -1))
    for bad in (dict(steps=0), dict(steps=1001), dict(steps=10, spacing=0.5), dict(steps=10, spacing=float("nan"))):
        with pytest.raises(ValueError):
            ddim_timesteps(1000, **bad)


def test_one_rule_resolves_every_sampling_plan():
    """sampling_plan.resolve_plan: the sampler and its steps for the model's own samplers, land's
    defaults, compositions and MCMC, with every default from one place."""
    from trajdiffuser.errors import UserError
    from trajdiffuser.sampling_plan import (COMPOSED_SAMPLER, DDIM_SPACING, DDIM_STEPS, DDIM_STEPS_UNGUIDED,
                                            LAND_COMPOSED_SPACING, LAND_COMPOSED_STEPS, LAND_STEPS, MCMC_LEVELS,
                                            NEGATION_SAMPLER, REVERSE_STEPS,
                                            ModelFacts, SamplerSettings, composed_request, resolve_plan, timesteps)

    plain, student = ModelFacts(1000), ModelFacts(1000, has_student=True)
    spec = {"op": "product", "terms": [{"energy": "model"}, {"energy": "stc_aoa"}]}
    cases = [  # (model, kwargs) -> (sampler, steps, method, composed)
        (plain, {}, ("ddim", DDIM_STEPS, "ddim", False)),
        (plain, dict(for_land=True), ("ddim", LAND_STEPS, "ddim", False)),  # even steps (below)
        (student, dict(for_land=True), ("distilled", 1, "ddim", False)),
        (student, dict(steps=9), ("distilled", 1, "ddim", False)),  # auto's distilled pass has no steps
        (student, dict(sampler="ddim", steps=9), ("ddim", 9, "ddim", False)),
        (plain, dict(sampler="ddpm"), ("ddpm", 1000, "ddpm", False)),
        (ModelFacts(200), dict(sampler="ddpm"), ("ddpm", 200, "ddpm", False)),  # DDPM's T is the schedule's
        (student, dict(compose=spec, for_land=True), ("reverse", LAND_COMPOSED_STEPS, "ddim", True)),
        (plain, dict(sampler="ddpm", compose=spec), ("reverse", 1000, "ddpm", True)),
        (plain, dict(sampler="mala"), ("mala", MCMC_LEVELS, "ddim", True)),  # the model's energy alone
        (plain, dict(sampler=None), ("ddim", DDIM_STEPS, "ddim", False)),  # none named: the model's DDIM
        # the same network evaluations: unguided DDIM takes twice the steps
        (plain, dict(sampler="ddim", conditioned=False), ("ddim", DDIM_STEPS_UNGUIDED, "ddim", False)),
        (plain, dict(sampler="ddim", guidance=0), ("ddim", DDIM_STEPS_UNGUIDED, "ddim", False)),
        (plain, dict(sampler="ddim", guidance=0, steps=7), ("ddim", 7, "ddim", False)),
        (student, dict(sampler=None, compose=spec), (COMPOSED_SAMPLER, MCMC_LEVELS, "ddim", True)),  # a composition's
        (student, dict(sampler="ddim", compose=spec), ("reverse", REVERSE_STEPS, "ddim", True)),  # named: reverse DDIM
        (plain, dict(sampling=SamplerSettings("hmc"), steps=7), ("hmc", 7, "ddim", True)),
        (plain, dict(sampling=SamplerSettings("reverse"), for_land=True), ("reverse", LAND_COMPOSED_STEPS, "ddim", True)),
    ]
    for model, kwargs, expected in cases:
        plan = resolve_plan(model, **{"sampler": "auto", **kwargs})
        assert (plan.sampler, plan.steps, plan.method, plan.composed) == expected, kwargs
    plan = resolve_plan(plain, sampling=SamplerSettings("mala"))
    assert plan == resolve_plan(plain, "mala") and (plan.mcmc_steps, plan.step_size, plan.step_scale) == (4, 0.05, "sigma2")
    assert timesteps(cosine_schedule(1000), resolve_plan(plain, "ddpm")) == list(range(999, -1, -1))
    # the model's own DDIM, a composition's reverse DDIM and the MCMC levels are spaced by
    # DDIM_SPACING (or as asked); land's own DDIM and its composed steps by their measured values
    assert resolve_plan(plain, "ddim").spacing == DDIM_SPACING > 1
    assert resolve_plan(plain, "reverse").spacing == resolve_plan(plain, "mala").spacing == DDIM_SPACING
    assert resolve_plan(plain, "hmc", spacing=2).spacing == 2
    assert resolve_plan(plain, "ddim", for_land=True).spacing == 1  # land's warm starts were measured even
    assert resolve_plan(student, compose=spec, for_land=True).spacing == LAND_COMPOSED_SPACING
    assert timesteps(cosine_schedule(1000), resolve_plan(plain, "mala")) == [854, 716, 586, 465, 354, 253, 164, 89, 32, 0]
    with pytest.raises(UserError, match="spacing"):  # checked whatever the sampler
        resolve_plan(plain, "mala", spacing=0)
    assert resolve_plan(plain, "ddim").guidance > 0 == resolve_plan(plain, "ddim", conditioned=False).guidance
    assert DDIM_STEPS_UNGUIDED == 2 * DDIM_STEPS  # one evaluation a step against guidance's two
    assert timesteps(cosine_schedule(1000), resolve_plan(plain, "ddim", 4, spacing=2)) == [562, 250, 62, 0]
    assert timesteps(cosine_schedule(1000), resolve_plan(plain, "ddim", 4, spacing=1)) == [750, 500, 250, 0]
    assert timesteps(cosine_schedule(1000), resolve_plan(plain, "reverse", 4, spacing=1)) == [750, 500, 250, 0]
    with pytest.raises(UserError):
        resolve_plan(plain, "ddim", spacing=0.9)
    assert composed_request("ddim") is None and composed_request("ula", 3).steps == 3
    assert composed_request(None) is None and composed_request(None, compose=spec).sampler == COMPOSED_SAMPLER
    negation = {"op": "product", "terms": [{"op": "negation", "terms": [{"energy": "model"}, {"energy": "stc_aoa"}]}]}
    assert composed_request(None, compose=negation).sampler == NEGATION_SAMPLER != COMPOSED_SAMPLER
    for model, kwargs, message in [(plain, dict(sampler="distilled"), "no distilled sampler"),
                                   (student, dict(sampler="distilled", steps=5), "one step"),
                                   (student, dict(sampler="distilled", compose=spec), "cannot sample a composition"),
                                   (plain, dict(sampler="ddpm", steps=5), "DDPM runs all T = 1000"),
                                   (plain, dict(sampler="ddim", steps=5000), r"\[1, 1000\]"),
                                   (plain, dict(sampler="nope"), "not known")]:
        with pytest.raises(UserError, match=message):
            resolve_plan(model, **kwargs)


def test_the_network_takes_the_models_schedule():
    """eps = grad E / sigma_t with sigma_t of the schedule the model samples with (the checkpoint's)."""
    net = EnergyModel(NetConfig("unet1d", **{**TINY_NET, "dims": tuple(TINY_NET["dims"])}))
    torch.testing.assert_close(net.sigma, cosine_schedule(1000).sigma, rtol=0, atol=0)
    short = cosine_schedule(100)
    scaler = TrajectoryScaler(np.zeros((N_CHANNELS, 20)), np.ones((N_CHANNELS, 20)), np.zeros(4), np.ones(4),
                              np.full((N_CHANNELS, 20), -50.0), np.full((N_CHANNELS, 20), 50.0))
    model = TrajDiffuser(net, scaler, short)
    assert model.net.sigma.shape == (100,) and torch.equal(model.net.sigma, short.sigma)


def test_checkpoint_round_trip(trained):
    out, trainer = trained
    model = TrajDiffuser.load(out)
    x = torch.randn(2, N_CHANNELS, 20)
    t, c = torch.tensor([3, 400]), torch.randn(2, model.config.n_cond)
    torch.testing.assert_close(model.net.eps(x, t, c), trainer.ema.module.eval().eps(x, t, c), rtol=0, atol=0)
    np.testing.assert_array_equal(model.scaler.center, trainer.scaler.center)
    doc = json.loads((out / "model.json").read_text())
    assert doc["dataset"]["fingerprint"] == trainer.fingerprint and doc["train"]["step"] == 60


def test_scaler_round_trip_and_floor(small_store):
    rec = small_store.read()
    limits = rec["problem"][:, 14:18]
    sc = TrajectoryScaler.fit(rec["z"], rec["t_f"], limits)
    z, t_f = sc.decode(sc.encode(rec["z"], rec["t_f"]))
    np.testing.assert_allclose(z, rec["z"], atol=1e-5)
    np.testing.assert_allclose(t_f, rec["t_f"], rtol=1e-6)
    assert sc.scale.min() >= 0.02  # omega_1 is ~1e-15 everywhere: no 1e15 scale factors
    x = sc.encode(rec["z"], rec["t_f"])
    inside = (x >= torch.as_tensor(sc.lo, dtype=torch.float32)) & (x <= torch.as_tensor(sc.hi, dtype=torch.float32))
    assert inside.float().mean() > 0.99  # the box holds the central 99 % (widened), not the outliers
    clipped = sc.clip_x0()(torch.full_like(x, 1e6))
    assert torch.equal(clipped, torch.as_tensor(sc.hi, dtype=torch.float32).expand_as(x))
    assert boundary_mask(20).sum() == 14 + 15


@pytest.mark.parametrize("damage", ["weights", "flipped", "json", "foreign", "missing"])
def test_corrupt_or_foreign_checkpoint(trained, tmp_path, capsys, damage):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(trained[0], bad)
    if damage == "weights":
        (bad / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    elif damage == "flipped":  # one bit of one weight: the file still parses, the recorded hash differs
        data = bytearray((bad / "model.safetensors").read_bytes())
        data[-5] ^= 0x10
        (bad / "model.safetensors").write_bytes(bytes(data))
    elif damage == "json":
        (bad / "model.json").write_text("{oops")
    elif damage == "foreign":
        (bad / "model.json").write_text(json.dumps({"format": "someone.else"}))
    else:
        (bad / "model.json").unlink()
    with pytest.raises(ModelError):
        TrajDiffuser.load(bad)
    assert main(["sample", "--model", str(bad), "--n", "2", "--out", str(tmp_path / "s.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("trajdiffuser: error:") and len(err.splitlines()) == 1


def test_sample_cli_writes_physical_samples(trained, tmp_path, capsys):
    problem_path = tmp_path / "p.json"
    problem = sample_problem(3, 1)
    problem_path.write_text(problem.to_json())
    out = tmp_path / "s.npz"
    assert main(["sample", "--model", str(trained[0]), "--problem", str(problem_path), "--n", "4",
                 "--steps", "5", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n"] == 4 and report["wall_s"] > 0
    with np.load(out) as f:
        assert f["z"].shape == (4, 17, 20) and f["t_f"].shape == (4,)
        np.testing.assert_array_equal(f["z"][:, :14, 0], np.broadcast_to(problem.x0, (4, 14)))
    assert main(["sample", "--model", str(trained[0]), "--sampler", "ddpm", "--steps", "5", "--out", str(out)]) == 2


def test_train_cli_and_resume(small_store, tmp_path, capsys):
    out = tmp_path / "cli_model"
    args = ["train", "--data", str(small_store.path), "--out", str(out), "--steps", "4", "--batch", "4", "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["step"] == 4 and (out / "model.safetensors").is_file()
    assert main(args) == 2  # an existing run is not silently restarted
    assert "pass --resume" in capsys.readouterr().err
    assert main(args[:-3] + ["--steps", "6", "--resume", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["step"] == 6
    assert TrajDiffuser.load(out).meta["train"]["step"] == 6
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(out)]) == 2


@pytest.mark.slow
def test_evaluate_cli(small_store, trained, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["evaluate", "samples", "--data", str(small_store.path), "--model", str(trained[0]),
                 "--problems", "2", "--samples", "2", "--steps", "3", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_problems"] == 2 and set(report["dynamics_violation"]) == {"r", "v", "q", "omega", "m"}
    for g in report["dynamics_violation"].values():
        assert g["straight_line_mean"] > 0
    for name in ("evaluation.json", "dynamics_violation.png", "comparison.png"):
        assert (out / name).stat().st_size > 0
    assert report["compose"] is None and report["steps"] == 3
    assert main(["evaluate", "samples", "--data", str(small_store.path), "--model", str(trained[0]),
                 "--problems", "1", "--samples", "2", "--steps", "3", "--compose", "product:dynamics",
                 "--out", str(tmp_path / "composed"), "--json"]) == 0
    composed = json.loads(capsys.readouterr().out)
    assert composed["compose"] == "product(model, dynamics)" and composed["sampling"]["steps"] == 3


def test_robust_scaling_is_median_and_interquartile_range():
    """The scaler's rule (scikit-learn's RobustScaler defaults, in numpy): median, 25-75 %
    range with linear interpolation, a constant column scaled by 1."""
    from trajdiffuser.diffusion.representation import robust_center_scale

    x = np.array([[1.0, 5.0, 2.0], [2.0, 5.0, 100.0], [3.0, 5.0, 4.0], [4.0, 5.0, 3.0], [10.0, 5.0, 1.0]])
    center, scale = robust_center_scale(x)
    np.testing.assert_allclose(center, [3.0, 5.0, 3.0])
    np.testing.assert_allclose(scale, [4.0 - 2.0, 1.0, 4.0 - 2.0])


def test_the_physics_term_is_confined_to_low_noise_and_weights_the_first_interval(small_store, tmp_path):
    """`--physics-t-max T`: only examples drawn below step T pay the defect (here none of the
    batch is, so the loss is the plain one to the bit); `--physics-first-interval W`: the first
    interval's squared defect counts W times in the mean; both are refused out of range."""
    from trajdiffuser.errors import UserError

    base = tmp_path / "base"
    Trainer(TrainConfig(data=str(small_store.path), out=str(base), steps=2, batch=4, net=TINY_NET)).run()
    common = dict(data=str(small_store.path), steps=1, batch=4, lr=1e-9, init_from=str(base))
    plain = Trainer(TrainConfig(out=str(tmp_path / "plain"), **common))
    idx, seed = torch.arange(4), 1
    t = torch.randint(0, 1000, (4,), generator=torch.Generator().manual_seed(seed))  # loss_on's first draw
    assert int(t.min()) >= 1
    confined = Trainer(TrainConfig(out=str(tmp_path / "low"), physics=1.0, physics_t_max=int(t.min()), **common))
    everywhere = Trainer(TrainConfig(out=str(tmp_path / "all"), physics=1.0, **common))
    losses = [float(r.batch_loss(idx, torch.Generator().manual_seed(seed)).detach()) for r in (plain, confined, everywhere)]
    assert losses[0] == losses[1] < losses[2]

    x = everywhere.train.x[:3] + 0.1 * torch.randn(everywhere.train.x[:3].shape, generator=torch.Generator().manual_seed(0))
    K1 = x.shape[-1] - 1  # intervals
    total = everywhere.defect.per_sample(x) * K1  # sum of the per-interval squared defects
    first = (everywhere.defect.per_sample(x, first_interval_weight=4.0) * (K1 + 3) - total) / 3
    assert torch.all(first > 0)
    torch.testing.assert_close(everywhere.defect.per_sample(x, first_interval_weight=0.0) * (K1 - 1), total - first)
    assert torch.equal(everywhere.defect.per_sample(x, first_interval_weight=1.0), everywhere.defect.per_sample(x))
    for bad in (dict(physics=-1.0), dict(physics_t_max=0), dict(physics_t_max=2.5), dict(physics_first_interval=-1.0),
                dict(physics_first_interval=float("nan"))):
        with pytest.raises(UserError, match=next(iter(bad))):
            TrainConfig(data=str(small_store.path), out=str(tmp_path / "x"), **bad)


def test_a_physics_fine_tune_starts_from_the_model_and_pays_the_defect(small_store, tmp_path):
    """`train --init-from DIR --physics W`: the run starts from DIR's weights and scaler (so at
    a tiny learning rate it stays next to them), and its training loss carries the dynamics
    defect of the denoised estimate on top of the denoising loss."""
    from trajdiffuser.diffusion.checkpoint import load_model

    base = tmp_path / "base"
    Trainer(TrainConfig(data=str(small_store.path), out=str(base), steps=4, batch=4, net=TINY_NET)).run()
    plain = Trainer(TrainConfig(data=str(small_store.path), out=str(tmp_path / "plain"), steps=1, batch=4, lr=1e-9,
                                init_from=str(base)))
    physics = Trainer(TrainConfig(data=str(small_store.path), out=str(tmp_path / "ft"), steps=1, batch=4, lr=1e-9,
                                  init_from=str(base), physics=1.0))
    idx = torch.arange(4)
    with_defect = float(physics.batch_loss(idx, torch.Generator().manual_seed(1)).detach())
    without = float(plain.batch_loss(idx, torch.Generator().manual_seed(1)).detach())
    assert math.isfinite(with_defect) and with_defect > without > 0
    physics.run()
    start, tuned = load_model(base), load_model(tmp_path / "ft")
    assert np.array_equal(start.scaler.center, tuned.scaler.center)
    for a, b in zip(start.net.parameters(), tuned.net.parameters()):
        assert torch.allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("guidance, chain_steps", [(0.0, None), (1.0, None), (1.0, 5)])
def test_the_chain_physics_term_is_the_defect_of_the_samplers_last_steps(small_store, tmp_path, guidance,
                                                                          chain_steps):
    """`--physics-chain W`: the term is the dynamics defect of what the default DDIM's last
    CHAIN_STEPS steps (or `--physics-chain-steps N`) draw (samplers.sample_ddim, inpainted,
    clipped, with the run's `--physics-chain-guidance`) from the noised examples, at their own
    t_f; it reaches the weights through every step and is refused out of range."""
    from trajdiffuser.diffusion.samplers import sample_ddim
    from trajdiffuser.errors import UserError
    from trajdiffuser.sampling_plan import CHAIN_STEPS, DDIM_SPACING, DDIM_STEPS

    base = tmp_path / "base"
    Trainer(TrainConfig(data=str(small_store.path), out=str(base), steps=2, batch=4, net=TINY_NET)).run()
    run = Trainer(TrainConfig(data=str(small_store.path), out=str(tmp_path / "chain"), steps=1, batch=4, lr=1e-9,
                              init_from=str(base), physics_chain=1.0, physics_chain_guidance=guidance,
                              **({} if chain_steps is None else {"physics_chain_steps": chain_steps})))
    x0, cond = run.train.x[:4], run.train.cond[:4]
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(3))
    known = run.mask[None].expand(4, -1, -1)
    inpainted = torch.tensor([False, True, True, True])
    term = run._chain_defect(run.net, x0, cond, noise, known, inpainted)
    chosen = [1]  # CHAIN_FRACTION of 4 examples: the first inpainted one
    steps = ddim_timesteps(1000, DDIM_STEPS, DDIM_SPACING)[-(chain_steps or CHAIN_STEPS):]
    ab = run.schedule.alpha_bar[steps[0]]
    start = ab.sqrt() * x0[chosen] + (1 - ab).sqrt() * noise[chosen]
    mask, values = known[chosen], x0[chosen]
    drawn = sample_ddim(lambda x, t: run.net.eps(x, t, cond[chosen], guidance=guidance), start, run.schedule, steps,
                        inpaint=lambda x: torch.where(mask, values, x), clip_x0=run.clip)
    drawn = torch.cat([drawn[:, :TF_ROW], x0[chosen][:, TF_ROW:]], dim=1)
    # float32 through three network passes with and without a graph: equal to ~1e-6, not to the bit
    torch.testing.assert_close(term, run.defect.per_sample(drawn.detach()).mean(), rtol=1e-5, atol=1e-5)
    grads = torch.autograd.grad(term, [p for p in run.net.parameters()], allow_unused=True)
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)
    for bad in (-1.0, float("inf")):
        with pytest.raises(UserError, match="physics_chain"):
            TrainConfig(data=str(small_store.path), out=str(tmp_path / "x"), physics_chain=bad)
        with pytest.raises(UserError, match="physics_chain_guidance"):
            TrainConfig(data=str(small_store.path), out=str(tmp_path / "x"), physics_chain_guidance=bad)
    for bad in (0, DDIM_STEPS + 1, 2.5):
        with pytest.raises(UserError, match="physics_chain_steps"):
            TrainConfig(data=str(small_store.path), out=str(tmp_path / "x"), physics_chain_steps=bad)


def test_classifier_free_guidance_is_the_guided_energys_gradient(trained):
    """guidance w: eps = eps_c + w (eps_c - eps_u), the gradient of (1 + w) E_c - w E_u; an
    unconditional draw is unchanged; the plan carries GUIDANCE for a conditioned draw of the
    energy (its own ddim / ddpm, and the model's term of a composition: compose.ModelEnergy,
    whose gradient is the guided eps), none for the distilled student or an unconditioned one."""
    from trajdiffuser.errors import UserError
    from trajdiffuser.sampling_plan import GUIDANCE, resolve_plan

    model = TrajDiffuser.load(trained[0])
    problem = sample_problem(3, 2)
    x, t = torch.randn(3, N_CHANNELS, 20, generator=torch.Generator().manual_seed(2)), torch.tensor([10, 300, 900])
    cond, none = model.condition(problem, 3), model.condition(None, 3)
    e_c, e_u = model.net.eps(x, t, cond), model.net.eps(x, t, none)
    torch.testing.assert_close(model.net.eps(x, t, cond, guidance=1.5), e_c + 1.5 * (e_c - e_u), rtol=1e-3, atol=2e-4)
    torch.testing.assert_close(model.net.eps(x, t, none, guidance=1.5), e_u, rtol=1e-3, atol=2e-4)
    assert resolve_plan(model, "ddim").guidance == GUIDANCE and resolve_plan(model, "ddim", guidance=0).guidance == 0
    assert resolve_plan(model, "ula").guidance == GUIDANCE and resolve_plan(model, "ula", conditioned=False).guidance == 0
    from trajdiffuser.compose import ModelEnergy, build

    guided_energy = ModelEnergy(model, cond, guidance=1.5)
    torch.testing.assert_close(guided_energy.eps(x, t), e_c + 1.5 * (e_c - e_u), rtol=1e-3, atol=2e-4)
    built = build({"energy": "model"}, model, problem, 3, guidance=1.5).energy
    # a built leaf combines the two halves' gradients after the backward pass (compose.SharedEps):
    # the same eps to float32 round-off of (1 + w) eps_c - w eps_u
    torch.testing.assert_close(built.eps(x, t), guided_energy.eps(x, t), rtol=1e-3, atol=2e-4)
    guided, plain = model.sample(problem, n=2, steps=4), model.sample(problem, n=2, steps=4, guidance=0)
    assert guided.guidance == GUIDANCE and plain.guidance == 0 and not np.array_equal(guided.z, plain.z)
    np.testing.assert_array_equal(model.sample(None, n=2, steps=4).z, model.sample(None, n=2, steps=4, guidance=0).z)
    for bad in (-1.0, float("nan"), 100.0):
        with pytest.raises(UserError, match="guidance"):
            model.sample(problem, n=1, steps=2, guidance=bad)


def test_guidance_is_applied_only_at_the_levels_below_its_limit(trained):
    """The model's own ddim is guided at the levels t <= GUIDANCE_BELOW by default and unguided
    above (one network pass there): the draw equals a sampler whose eps switches at that level,
    and differs from one guided everywhere; composed energies and land's steps are guided at
    every level, and a limit asked of them is refused, as is one outside the schedule. A draw
    conditioned on the vehicle alone (boundary=False) is guided at every level by default."""
    from trajdiffuser.diffusion.samplers import sample_ddim
    from trajdiffuser.errors import UserError
    from trajdiffuser.sampling_plan import GUIDANCE, GUIDANCE_BELOW, resolve_plan, timesteps

    model = TrajDiffuser.load(trained[0])
    T = model.schedule.T
    plan = resolve_plan(model, "ddim")
    assert plan.guidance_below == GUIDANCE_BELOW < T - 1
    levels = timesteps(model.schedule, plan)
    assert min(levels) <= GUIDANCE_BELOW < max(levels)  # the default plan has steps on both sides
    assert resolve_plan(model, "ddim", conditioned=False).guidance_below is None  # unguided: nothing to limit
    assert resolve_plan(model, "ula").guidance_below == T - 1
    assert resolve_plan(model, "ddim", for_land=True).guidance_below == T - 1
    assert resolve_plan(model, "ddim", posed=False).guidance_below == T - 1  # vehicle-only: every level
    assert resolve_plan(model, "ddim", posed=False, guidance_below=100).guidance_below == 100
    assert resolve_plan(model, "ddim", guidance_below=T - 1).guidance_below == T - 1
    for bad, kwargs in ((-1, {}), (T, {}), (1.5, {}), (100, dict(sampler="ula")), (100, dict(for_land=True))):
        with pytest.raises(UserError, match="guidance-below"):
            resolve_plan(model, kwargs.pop("sampler", "ddim"), guidance_below=bad, **kwargs)
    problem = sample_problem(3, 2)
    n, seed = 2, 4
    drawn = model.sample(problem, n=n, seed=seed)
    assert drawn.guidance_below == GUIDANCE_BELOW and drawn.guidance == GUIDANCE
    everywhere = model.sample(problem, n=n, seed=seed, guidance_below=T - 1)
    assert everywhere.guidance_below == T - 1 and not np.allclose(drawn.z, everywhere.z)
    assert model.sample(problem, n=n, seed=seed, boundary=False).guidance_below == T - 1
    from trajdiffuser.compose import draw

    composed_route = draw(model, problem, n, seed=seed, guidance_below=T - 1)  # compose.draw passes it on
    assert composed_route.guidance_below == T - 1
    np.testing.assert_array_equal(composed_route.z, everywhere.z)
    # the same draws by hand: the guided eps at t <= the limit (the limit itself included: 465 is
    # a level the plan visits), the conditioned one above
    cond = model.condition(problem, n)
    assert 465 in levels
    for limit in (GUIDANCE_BELOW, 465):
        calls = []

        def eps(x, t):
            guided = int(t.max()) <= limit
            calls.append(guided)
            return model.net.eps(x, t, cond, guidance=GUIDANCE if guided else 0.0)

        x = torch.randn((n, N_CHANNELS, model.K), generator=torch.Generator().manual_seed(seed))
        by_hand = sample_ddim(eps, x, model.schedule, levels, inpaint=model.inpainter(problem, n),
                              clip_x0=model.scaler.clip_x0(), held=model.held_row)
        z, t_f = model.scaler.decode(by_hand, problem)
        ours = drawn if limit == GUIDANCE_BELOW else model.sample(problem, n=n, seed=seed, guidance_below=limit)
        np.testing.assert_allclose(ours.z, z, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ours.t_f, t_f, rtol=1e-6)
        assert calls.count(True) == sum(level <= limit for level in levels) and False in calls


def test_omega_as_the_integral_of_the_torque_round_trips(small_store):
    """With a rate map the omega rows after node 0 hold the residual to the torque integral:
    zero (to the optimizer's tolerance) on optimizer solutions of this vehicle (J = 0.01 I, so
    no gyroscopic term), exactly invertible, the same through the differentiable decode, and
    the final rate is the final condition."""
    from trajdiffuser.diffusion.representation import rate_map_of, rates_to_residuals
    from trajdiffuser.layout import OMEGA

    rec = small_store.read()
    problems = small_store.problems("converged")
    rate_map = rate_map_of(problems[0])
    residuals = rates_to_residuals(rec["z"], rec["t_f"], rate_map)[:, OMEGA, 1:]
    assert np.abs(residuals).max() < 1e-6 < np.abs(np.diff(rec["z"][:, OMEGA], axis=2)).max()
    plain = TrajectoryScaler.fit(rec["z"], rec["t_f"], rec["problem"][:, 14:18])
    sc = plain.with_rate_map(rec["z"], rec["t_f"], rate_map)
    x = sc.encode(rec["z"], rec["t_f"])
    z, t_f = sc.decode(x)
    np.testing.assert_allclose(z, rec["z"], atol=1e-5)
    np.testing.assert_allclose(t_f, rec["t_f"], rtol=1e-6)
    z_torch, _ = sc.decode_differentiable(x.double())
    np.testing.assert_allclose(z_torch.numpy(), z, atol=1e-9)
    again_x = sc.encode_differentiable(torch.as_tensor(rec["z"]), torch.as_tensor(rec["t_f"]))
    np.testing.assert_allclose(again_x.numpy(), x.numpy(), atol=1e-5)
    # the other entries keep their scaled values (a fine-tune starts in the same space)
    keep = ~sc.derived()
    np.testing.assert_array_equal(x.numpy()[:, keep], plain.encode(rec["z"], rec["t_f"]).numpy()[:, keep])
    # the residuals are fixed entries, zero: clipped and inpainted there; a decoded sample ends
    # at omega = 0 whatever they say
    derived = torch.as_tensor(sc.derived())
    assert derived[OMEGA, 1:].all() and derived.sum() == 3 * (sc.K - 1)
    noisy = x.clone()
    noisy[:, OMEGA, 1:] += 1.0
    z_noisy, _ = sc.decode(noisy)
    assert np.all(z_noisy[:, OMEGA, -1] == 0) and not np.allclose(z_noisy[:, OMEGA, 1:-1], z[:, OMEGA, 1:-1])
    zero = lambda v: np.abs(rates_to_residuals(*sc.decode(v), rate_map)[:, OMEGA, 1:]).max() < 1e-6  # noqa: E731
    assert zero(sc.clip_x0()(noisy)) and not zero(noisy)
    mask, values = sc.boundary(problems[:1])
    assert (mask & derived).equal(derived) and zero(torch.where(derived, values, noisy[:1]))
    # it survives the checkpoint's arrays, and is another scaled space
    again = TrajectoryScaler.from_arrays(sc.to_arrays())
    np.testing.assert_array_equal(again.rate_map, rate_map)
    assert again.sha256() == sc.sha256() != plain.sha256()



def test_states_as_the_simulation_of_the_thrust_round_trip(small_store):
    """With the vehicle's constants the states after node 0 hold their residuals to the
    simulation of the thrust: zero (to the optimizer's tolerance) on optimizer solutions,
    exactly invertible, the same through the differentiable decode; a decoded draw follows
    the dynamics in every interval but the last whatever the network makes of them."""
    from trajdiffuser.layout import M_ROW
    from trajdiffuser.optimizer.discretize import node_defects
    from trajdiffuser.torch_dynamics import Dynamics6DoF

    rec = small_store.read()
    problems = small_store.problems("converged")
    vehicle = Dynamics6DoF(problems[0]).constants().numpy()
    plain = TrajectoryScaler.fit(rec["z"], rec["t_f"], rec["problem"][:, 14:18])
    sc = plain.with_simulated_states(rec["z"], rec["t_f"], vehicle)
    x = sc.encode(rec["z"], rec["t_f"])
    z, t_f = sc.decode(x)
    np.testing.assert_allclose(z, rec["z"], atol=1e-5)
    z_torch, _ = sc.decode_differentiable(x.double())
    np.testing.assert_allclose(z_torch.numpy(), z, atol=1e-9)
    keep = ~sc.derived()
    np.testing.assert_array_equal(x.numpy()[:, keep], plain.encode(rec["z"], rec["t_f"]).numpy()[:, keep])
    derived = torch.as_tensor(sc.derived())
    assert derived[:14, 1:-1].all() and derived[M_ROW, -1] and derived.sum() == 14 * (sc.K - 2) + 1
    noisy = x.clone() + 0.3 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0))

    def follows(v):  # every interval but the last follows the dynamics (the metrics' propagation)
        zs, ts = sc.decode(v)
        return all(np.abs(node_defects(zi, ti, p)[:-1]).max() < 1e-9 for zi, ti, p in zip(zs, ts, problems))
    assert follows(sc.clip_x0()(noisy)) and not follows(noisy)
    mask, values = sc.boundary(problems[:2])
    inpainted = torch.where(mask, values, noisy[:2])
    assert follows(inpainted)
    zb, _ = sc.decode(inpainted)
    for zi, p in zip(zb, problems[:2]):  # node 0 is the initial state, node K-1 the final conditions
        np.testing.assert_allclose(zi[:14, 0], p.x0, atol=1e-6)
        np.testing.assert_allclose(zi[6:10, -1], p.q_f, atol=1e-6)
    again = TrajectoryScaler.from_arrays(sc.to_arrays())
    np.testing.assert_array_equal(again.vehicle, vehicle)
    assert again.sha256() == sc.sha256() != plain.sha256()
    # trajectories that do not follow the dynamics cannot be simulated: refused
    bent = rec["z"].copy()
    bent[:, 0, 5] += 0.01
    with pytest.raises(ValueError, match="do not follow the equations of motion"):
        plain.with_simulated_states(bent, rec["t_f"], vehicle)
    with pytest.raises(ValueError, match="already"):
        sc.with_simulated_states(rec["z"], rec["t_f"], vehicle)


def test_a_fine_tune_into_simulated_states_keeps_its_space_and_draws_dynamical_samples(small_store, trained,
                                                                                       tmp_path):
    """`train --init-from DIR --states-from-thrust`: DIR's scaler with the states re-fitted; a
    resumed run reads it back; its draws, conditioned or not, follow the dynamics in every
    interval but the last; the rate map cannot be added on top."""
    from trajdiffuser.diffusion.checkpoint import load_model
    from trajdiffuser.optimizer.discretize import node_defects

    kw = dict(steps=20, init_from=str(trained[0]), states_from_thrust=True, physics=0.3)
    first = Trainer(_config(small_store, tmp_path / "st", **kw))
    first.run(stop_after=10)
    assert first.scaler.vehicle is not None
    keep = ~first.scaler.derived()
    np.testing.assert_array_equal(first.scaler.center[keep], trained[1].scaler.center[keep])
    resumed = Trainer(_config(small_store, tmp_path / "st", **kw), resume=True)
    assert resumed.scaler.sha256() == first.scaler.sha256()
    resumed.run()
    model = load_model(tmp_path / "st")
    assert model.scaler.sha256() == first.scaler.sha256()
    problem = small_store.problems("converged")[0]
    for condition in (problem, None):
        s = model.sample(condition, n=2, steps=3)
        for z, t_f in zip(s.z, s.t_f):
            assert np.abs(node_defects(z, t_f, problem)[:-1]).max() < 1e-9
    with pytest.raises(UserError, match="already the simulation"):
        Trainer(_config(small_store, tmp_path / "both", steps=20, init_from=str(tmp_path / "st"),
                        omega_from_torque=True))


def test_physics_at_the_estimates_t_f_and_the_t_f_weight_change_the_training_loss_only(small_store, trained,
                                                                                       tmp_path):
    """--physics-estimate-t-f propagates the estimate at its own t_f (not the example's), and
    --t-f-weight weights the t_f row of a training step's denoising loss; validation is the
    plain denoising loss either way."""
    def losses(**kw):
        trainer = Trainer(_config(small_store, tmp_path / str(len(kw)) / "x", steps=20, init_from=str(trained[0]),
                                  physics=1.0, **kw))
        idx = torch.arange(min(6, trainer.n_train))
        out = []
        for create_graph in (True, False):
            g = torch.Generator().manual_seed(3)
            out.append(float(trainer.loss_on(trainer.net, trainer.train.x[idx], trainer.train.cond[idx], g,
                                             create_graph=create_graph).detach()))
        return out
    plain, estimate, weighted = losses(), losses(physics_estimate_t_f=True), losses(physics_estimate_t_f=False,
                                                                                   t_f_weight=5.0)
    assert plain[0] != estimate[0] and plain[0] != weighted[0]
    assert plain[1] == estimate[1] == weighted[1]

    def gradient(**kw):  # --physics-t-f-detached: the same loss, another gradient (t_f not moved by it)
        trainer = Trainer(_config(small_store, tmp_path / f"g{len(kw)}" / "x", steps=20,
                                  init_from=str(trained[0]), physics=1.0, physics_estimate_t_f=True, **kw))
        idx = torch.arange(min(6, trainer.n_train))
        loss = trainer.loss_on(trainer.net, trainer.train.x[idx], trainer.train.cond[idx],
                               torch.Generator().manual_seed(3), create_graph=True)
        return float(loss.detach()), torch.cat([g.flatten() for g in torch.autograd.grad(loss, list(
            trainer.net.parameters()))])
    (loss_a, grad_a), (loss_b, grad_b) = gradient(), gradient(physics_t_f_detached=True)
    assert loss_a == loss_b and not torch.allclose(grad_a, grad_b)
    with pytest.raises(UserError, match="t_f_weight"):
        _config(small_store, tmp_path / "bad", t_f_weight=-1.0)


def test_t_f_held_below_trains_t_f_as_a_known_entry_and_the_checkpoint_says_so(small_store, trained, tmp_path):
    """--t-f-held-below T: below step T the t_f row is clean, a known entry outside the loss
    (so the t_f weight cannot change a loss where every step is below T); the checkpoint
    records T and the model's samplers hold t_f there (samplers.HeldRow)."""
    from trajdiffuser.diffusion.checkpoint import load_model
    from trajdiffuser.diffusion.samplers import HeldRow

    def loss(**kw):
        trainer = Trainer(_config(small_store, tmp_path / f"l{len(list(tmp_path.iterdir()))}", steps=4,
                                  init_from=str(trained[0]), **kw))
        idx = torch.arange(min(6, trainer.n_train))
        return float(trainer.loss_on(trainer.net, trainer.train.x[idx], trainer.train.cond[idx],
                                     torch.Generator().manual_seed(3), create_graph=True).detach())

    assert loss(t_f_held_below=1000) == loss(t_f_held_below=1000, t_f_weight=5.0)
    assert loss(t_f_held_below=0) != loss(t_f_held_below=0, t_f_weight=5.0)
    trainer = Trainer(_config(small_store, tmp_path / "held", steps=4, init_from=str(trained[0]),
                              t_f_held_below=600))
    trainer.run()
    model = load_model(tmp_path / "held")
    assert model.config.t_f_held_below == 600 and model.held_row == HeldRow(TF_ROW, 600)
    assert load_model(trained[0]).held_row is None  # a model trained without it holds nothing
    problem = sample_problem(3, 5)
    draws = model.sample(problem, n=3, seed=1)
    assert np.isfinite(draws.t_f).all()
    with pytest.raises(UserError, match="t_f_held_below"):
        _config(small_store, tmp_path / "bad", t_f_held_below=-3)


def test_a_fine_tune_into_the_torque_integral_keeps_its_scaled_space_on_resume(small_store, trained, tmp_path):
    """`train --init-from DIR --omega-from-torque`: DIR's scaler with the omega rows re-fitted;
    a resumed run reads its own scaled space back (not a fresh fit of the data)."""
    from trajdiffuser.diffusion.checkpoint import load_model
    from trajdiffuser.layout import OMEGA

    kw = dict(steps=20, init_from=str(trained[0]), omega_from_torque=True)
    first = Trainer(_config(small_store, tmp_path / "om", **kw))
    first.run(stop_after=10)
    start = trained[1].scaler
    assert first.scaler.rate_map is not None
    keep = np.ones_like(start.center, dtype=bool)
    keep[OMEGA, 1:] = False
    np.testing.assert_array_equal(first.scaler.center[keep], start.center[keep])
    resumed = Trainer(_config(small_store, tmp_path / "om", **kw), resume=True)
    assert resumed.scaler.sha256() == first.scaler.sha256()
    resumed.run()
    model = load_model(tmp_path / "om")
    assert model.scaler.sha256() == first.scaler.sha256()
    # its draws, conditioned or not, keep the residuals at zero: omega is the torque's integral
    from trajdiffuser.diffusion.representation import rates_to_residuals

    for problem in (small_store.problems("converged")[0], None):
        s = model.sample(problem, n=2, steps=3)
        assert np.abs(rates_to_residuals(s.z, s.t_f, model.scaler.rate_map)[:, OMEGA, 1:-1]).max() < 1e-5
    # a fine-tune from another model without the flag resumed in that model's space too
    other = Trainer(_config(small_store, tmp_path / "ft", steps=20, init_from=str(tmp_path / "om")))
    other.run(stop_after=10)
    assert Trainer(_config(small_store, tmp_path / "ft", steps=20, init_from=str(tmp_path / "om")),
                   resume=True).scaler.sha256() == first.scaler.sha256()


def test_a_t_f_head_owns_t_f_s_noise_prediction_where_the_problem_is_posed_and_is_not_guided():
    """With NetConfig.t_f_head, on rows whose condition carries the initial state the t_f row's
    eps is (x - sqrt(alpha_bar) g(c)) / sigma whatever the backbone and the guidance, so its
    x_0 estimate is the head's regression g(c); the other rows still read the t_f row. Rows
    without the initial state (unconditional, vehicle-only) keep the backbone's t_f."""
    from trajdiffuser.diffusion.samplers import predict_x0

    torch.manual_seed(0)
    cfg = NetConfig(**{**TINY_NET, "dims": tuple(TINY_NET["dims"])}, cond_state=True, t_f_head=True)
    net = EnergyModel(cfg)
    x = torch.randn(3, N_CHANNELS, cfg.K)
    t = torch.tensor([800, 500, 420])
    c = torch.randn(3, cfg.n_cond)
    c[:, -1] = 1.0  # the initial state's flag
    ab = cosine_schedule(1000).alpha_bar[t].view(-1, 1)
    g = net.t_f_head(c)
    for guidance in (0.0, 1.0, 3.0):
        eps = net.eps(x, t, c, guidance=guidance)
        torch.testing.assert_close(eps[:, TF_ROW], (x[:, TF_ROW] - ab.sqrt() * g) / (1 - ab).sqrt())
        x0 = predict_x0(x, eps, ab.view(-1, 1, 1), None)
        torch.testing.assert_close(x0[:, TF_ROW], g.detach(), atol=1e-5, rtol=1e-5)
    moved = x.clone()
    moved[:, TF_ROW] += 1.0
    assert not torch.allclose(net.eps(moved, t, c)[:, :TF_ROW], net.eps(x, t, c)[:, :TF_ROW])
    for unposed in (torch.zeros_like(c), torch.cat([c[:, :-1], torch.zeros(3, 1)], dim=1)):
        eps = net.eps(x, t, unposed)
        backbone_only = EnergyModel(replace(cfg, t_f_head=False))
        backbone_only.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("t_f_head.")})
        torch.testing.assert_close(eps, backbone_only.eps(x, t, unposed))
    with pytest.raises(ValueError, match="whole image"):
        EnergyModel(NetConfig(**{**TINY_NET, "dims": tuple(TINY_NET["dims"])}, rows=(0, 1, 2), t_f_head=True))


def test_a_t_f_head_added_in_a_fine_tune_starts_from_a_fit_of_the_data_s_t_f(small_store, trained, tmp_path):
    """`train --init-from M --t-f-head`: M's weights, and a new head fitted to the examples'
    scaled t_f (closer than their mean); the checkpoint keeps it, every draw of a problem then
    has the head's t_f, and a fine-tune of that model keeps the head as it is."""
    from trajdiffuser.diffusion.checkpoint import load_model

    trainer = Trainer(_config(small_store, tmp_path / "head", steps=2, init_from=str(trained[0]), t_f_head=True,
                              head_fit_steps=300))
    before = load_model(trained[0]).net.state_dict()
    after = trainer.net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    c, t_f = trainer.train.cond, trainer.train.x[:, TF_ROW]
    with torch.no_grad():
        fit = (trainer.net.t_f_head(c) - t_f).pow(2).mean()
    assert fit < 0.5 * (t_f - t_f.mean()).pow(2).mean()
    torch.testing.assert_close(trainer.ema.module.t_f_head(c), trainer.net.t_f_head(c))
    trainer.run()
    model = load_model(tmp_path / "head")
    assert model.config.t_f_head
    problem = small_store.problems("converged")[0]
    draws = model.sample(problem, n=3, seed=2)
    cond = model.condition(problem, 1)
    with torch.no_grad():
        g = model.net.t_f_head(cond).double().numpy()[0]  # clamped as the samplers clamp x_0
    g = np.clip(g, model.scaler.lo[TF_ROW], model.scaler.hi[TF_ROW])
    expected = float((g * model.scaler.scale[TF_ROW] + model.scaler.center[TF_ROW]).mean())
    np.testing.assert_allclose(draws.t_f, np.repeat(expected, 3), rtol=1e-4)
    again = Trainer(_config(small_store, tmp_path / "again", steps=2, init_from=str(tmp_path / "head")))
    with torch.no_grad():
        torch.testing.assert_close(again.net.t_f_head(c), model.net.t_f_head(c))
    with pytest.raises(UserError, match="head_fit_steps"):
        _config(small_store, tmp_path / "bad", head_fit_steps=-1)


def test_cond_dropout_sets_the_share_of_unconditional_examples(small_store, tmp_path):
    """--cond-dropout P: about P of a step's examples see no condition and nothing inpainted
    (the paper's unconditional model); P outside (0, 1) is refused, by the config and by the CLI
    (exit 2): at 0 nothing would train the null condition guidance reads. The CLI's value
    reaches the run's config."""
    cond = torch.ones(4000, 8)
    for p in (0.05, 0.4):
        trainer = Trainer(_config(small_store, tmp_path / f"p{p}", cond_dropout=p))
        c, inpainted = trainer._dropped(cond, torch.Generator().manual_seed(0))
        unconditional = ~c.bool().any(dim=1)
        assert abs(float(unconditional.float().mean()) - p) < 0.03
        assert not inpainted[unconditional].any()
    for bad in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(UserError, match="cond_dropout"):
            _config(small_store, tmp_path / "bad", cond_dropout=bad)
    assert main(["train", "--data", str(small_store.path), "--out", str(tmp_path / "cli"), "--cond-dropout", "1"]) == 2
    assert main(["train", "--data", str(small_store.path), "--out", str(tmp_path / "cli"), "--cond-dropout", "0.3",
                 "--steps", "1", "--batch", "4"]) == 0
    assert json.loads((tmp_path / "cli" / "model.json").read_text())["train"]["config"]["cond_dropout"] == 0.3

