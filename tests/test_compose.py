"""C-TrajDiffuser composition: energy algebra, constraint energies, the STC, and the samplers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trajdiffuser.compose import (ConstraintEnergy, Energy, Mixture, ModelEnergy, Negation, Product, all_of,
                                  free_entries, gimbal, glideslope, hmc_step, inequality, level_sigma,
                                  mala_step, max_time, mcmc_step_sizes, sample_hmc, sample_mala,
                                  sample_reverse, sample_ula, stc_aoa, stc_aoa_violation, thrust_bounds)
from trajdiffuser.diffusion.model import TrajDiffuser
from trajdiffuser.diffusion.networks import EnergyModel, NetConfig
from trajdiffuser.diffusion.representation import N_CHANNELS, TrajectoryScaler
from trajdiffuser.diffusion.samplers import HeldRow, sample_ddim, sample_ddpm
from trajdiffuser.diffusion.schedule import cosine_schedule
from trajdiffuser.sampling_plan import ddim_timesteps
from trajdiffuser.optimizer.socp import stc_value

K = 20


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The tensors here are tiny: one thread avoids oversubscription on a busy machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _scaler(seed: int = 0) -> TrajectoryScaler:
    rng = np.random.default_rng(seed)
    return TrajectoryScaler(rng.normal(size=(N_CHANNELS, K)), rng.uniform(0.5, 2.0, size=(N_CHANNELS, K)),
                            np.zeros(4), np.ones(4), np.full((N_CHANNELS, K), -50.0), np.full((N_CHANNELS, K), 50.0))


def _encode(scaler: TrajectoryScaler, z: np.ndarray, t_f: np.ndarray) -> torch.Tensor:
    """scaler.encode in float64 (no float32 round-off near the constraint boundaries)."""
    img = np.concatenate([z, np.repeat(t_f.reshape(-1, 1, 1), z.shape[2], axis=2)], axis=1)
    return torch.as_tensor((img - scaler.center) / scaler.scale)


def _model(seed: int, T: int = 100) -> TrajDiffuser:
    torch.manual_seed(seed)
    net = EnergyModel(NetConfig("unet1d", K=K, dims=(4, 8, 8), emb_dim=8, kernel=3)).double()
    return TrajDiffuser(net, _scaler(), cosine_schedule(T))


@pytest.fixture(scope="module")
def models():
    m1, m2 = _model(1), _model(2)
    n = 3
    cond = m1.condition(None, n).double()
    x = torch.randn(n, N_CHANNELS, K, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    t = torch.tensor([3, 40, 97])
    return m1, m2, ModelEnergy(m1, cond), ModelEnergy(m2, cond), x, t


def _close(a, b, **kw):
    torch.testing.assert_close(a, b, rtol=kw.get("rtol", 1e-10), atol=kw.get("atol", 1e-10))


# ---------------------------------------------------------------------------------------
# algebra
# ---------------------------------------------------------------------------------------

def test_model_energy_matches_the_network(models):
    m1, _, e1, _, x, t = models
    cond = m1.condition(None, x.shape[0]).double()
    _close(e1.energy(x, t), m1.net.energy(x, t, cond) / m1.net.sigma[t])  # E_theta / sigma_t
    _close(e1.eps(x, t), m1.net.eps(x, t, cond))  # its gradient is the network's eps
    _close(ModelEnergy(m1, cond[:1]).energy(x, t), e1.energy(x, t))  # (1, 5) broadcasts


def test_product_of_one_model_is_the_model(models):
    _, _, e1, _, x, t = models
    for prod in (Product([e1]), 1.0 * e1):
        _close(prod.energy(x, t), e1.energy(x, t))
        _close(prod.eps(x, t), e1.eps(x, t))


def test_negation_without_the_negated_term_is_the_scaled_model(models):
    _, _, e1, e2, x, t = models
    neg = Negation(e1, e2, alpha0=1.3, alpha1=0.0)
    _close(neg.energy(x, t), 1.3 * e1.energy(x, t))
    _close(neg.eps(x, t), 1.3 * e1.eps(x, t))


@pytest.mark.parametrize("tempered", [False, True])
def test_mixture_of_a_model_with_itself_is_the_model(models, tempered):
    m1, _, e1, _, x, t = models
    mix = Mixture([e1, e1], weights=[1.0, 3.0], schedule=m1.schedule if tempered else None)
    # normalized weights: -T log(sum_i w_i exp(-E/T)) = E, so no constant is left
    _close(mix.energy(x, t), e1.energy(x, t), rtol=1e-9, atol=1e-9)
    _close(mix.eps(x, t), e1.eps(x, t), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("tempered", [False, True])
def test_composites_of_composites(models, tempered):
    m1, _, e1, e2, x, t = models
    schedule = m1.schedule if tempered else None
    comp = Product([Negation(e1, e2, 1.3, 0.3), Mixture([e1, e2], [1.0, 3.0], schedule)], [0.5, 2.0])
    E1, E2, g1, g2 = e1.energy(x, t), e2.energy(x, t), e1.eps(x, t), e2.eps(x, t)
    temp = level_sigma(m1.schedule, t).double() if tempered else torch.ones(3, dtype=torch.float64)
    logits = torch.stack([-E1 / temp + math.log(0.25), -E2 / temp + math.log(0.75)], dim=1)
    mix = -temp * torch.logsumexp(logits, dim=1)
    pi = torch.softmax(logits, dim=1)[:, :, None, None]
    _close(comp.energy(x, t), 0.5 * (1.3 * E1 - 0.3 * E2) + 2.0 * mix)
    _close(comp.eps(x, t), 0.5 * (1.3 * g1 - 0.3 * g2) + 2.0 * (pi[:, 0] * g1 + pi[:, 1] * g2))
    # shorthand
    _close((e1 + 2 * e2).energy(x, t), E1 + 2 * E2)
    _close((comp + e1).eps(x, t), comp.eps(x, t) + g1)


def test_tempered_mixture_is_the_mixture_of_level_densities():
    sched = cosine_schedule(100)
    a, b = _Gaussian([0.0, 0.0], 1.0, sched), _Gaussian([2.0, -1.0], 0.5, sched)
    x = torch.randn(5, 2, dtype=torch.float64)
    t = torch.tensor([0, 10, 50, 80, 99])
    s = level_sigma(sched, t).double()
    mix = Mixture([a, b], [0.3, 0.7], schedule=sched).energy(x, t)
    expected = 0.3 * torch.exp(-a.energy(x, t) / s) + 0.7 * torch.exp(-b.energy(x, t) / s)
    _close(torch.exp(-mix / s), expected)


# ---------------------------------------------------------------------------------------
# constraints
# ---------------------------------------------------------------------------------------

def _random_quaternions(rng, shape):
    q = rng.normal(size=(*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _stc_states(rng, n: int) -> np.ndarray:
    """(n, 17, K) physical trajectories whose nodes mix slow/fast and small/large angles of attack.

    Group A (first quarter): every node slow (satisfied); group B (second quarter): every node
    fast with a large angle of attack (violated); the rest random (mixed)."""
    z = rng.normal(size=(n, 17, K))
    q = _random_quaternions(rng, (n, K))
    axis = np.stack([q[..., 0]**2 + q[..., 1]**2 - q[..., 2]**2 - q[..., 3]**2,
                     2 * (q[..., 1] * q[..., 2] + q[..., 0] * q[..., 3]),
                     2 * (q[..., 1] * q[..., 3] - q[..., 0] * q[..., 2])], axis=-1)  # C_{I<-B} e1
    w = rng.normal(size=(n, K, 3))
    w -= np.sum(w * axis, -1, keepdims=True) * axis
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    theta = np.radians(rng.uniform(0, 20, size=(n, K)))  # angle of attack, half of it within 10 deg
    speed = rng.uniform(0, 4, size=(n, K))
    a, b = n // 4, n // 2
    speed[:a] = rng.uniform(0, 1.9, size=(a, K))
    speed[a:b] = rng.uniform(2.1, 4, size=(b - a, K))
    theta[a:b] = np.radians(rng.uniform(30, 170, size=(b - a, K)))
    direction = np.cos(theta)[..., None] * axis + np.sin(theta)[..., None] * w
    v = -speed[..., None] * direction
    random_dir = rng.uniform(size=(n, K)) < 0.3  # some nodes: any direction at all
    d = rng.normal(size=(int(random_dir.sum()), 3))
    v[random_dir] = speed[random_dir][:, None] * d / np.linalg.norm(d, axis=1, keepdims=True)
    z[:, 3:6, :] = v.transpose(0, 2, 1)
    z[:, 6:10, :] = q.transpose(0, 2, 1)
    return z


def test_stc_violation_matches_the_optimizers_cstc():
    rng = np.random.default_rng(1)
    z = _stc_states(rng, 64)
    h = np.stack([stc_value(zi, 2.0, math.radians(10.0)) for zi in z])  # unit quaternions here
    scaled = z.copy()
    scaled[:, 6:10, :] *= rng.uniform(0.5, 2.0, size=(64, 1, K))  # not unit: normalized inside
    zt = torch.as_tensor(scaled)
    viol = stc_aoa_violation(zt, V_alpha=2.0, alpha_max_deg=10.0).numpy()
    assert viol.shape == (64, K)
    np.testing.assert_array_equal(viol > 0, h > 0)  # violated exactly where the cSTC is
    assert 0.2 < (h > 0).mean() < 0.8 and ((h < 0) | (h == 0)).any()
    np.testing.assert_allclose(stc_aoa_violation(zt, 2.0, 10.0, form="cstc").numpy(), h, atol=1e-12)
    # the satisfied amount is max(V_alpha - |v|, -c): positive where satisfied
    assert np.all(-viol[h <= 0] >= 0)


def test_constraint_energy_is_zero_exactly_where_satisfied():
    rng = np.random.default_rng(2)
    scaler = _scaler(3)
    z = _stc_states(rng, 32)
    x = _encode(scaler, z, np.full(32, 5.0))
    t = torch.zeros(32, dtype=torch.long)
    prod = ConstraintEnergy(stc_aoa(2.0, 10.0), scaler, lam=10.0)
    z_dec, t_f_dec = prod.decode(x)
    np.testing.assert_allclose(z_dec.numpy(), z, atol=1e-12)
    np.testing.assert_allclose(t_f_dec.numpy(), 5.0)
    violated = prod.violated(x)
    e = prod.energy(x, t)
    assert violated[:8].sum() == 0 and violated[8:16].all()
    assert torch.all(e[~violated.any(1)] == 0) and torch.all(e[violated.any(1)] > 0)
    # negate: the squared satisfied amount, zero exactly where every node violates
    neg = ConstraintEnergy(stc_aoa(2.0, 10.0), scaler, lam=10.0, negate=True)
    e_neg = neg.energy(x, t)
    assert torch.all(e_neg[violated.all(1)] == 0) and torch.all(e_neg[~violated.all(1)] > 0)
    # -grad points to feasibility: a small step lowers the squared violation of every violated sample
    eps = prod.eps(x, t)
    step = 1e-4 / eps.flatten(1).norm(dim=1).clamp(min=1e-12)[:, None, None]
    bad = violated.any(1)
    assert torch.all(prod.energy(x - step * eps, t)[bad] < e[bad])
    # descending a Negation's -E1 term (ascending E1) raises the satisfied amount
    eps_neg = Negation(prod, neg, 1.0, 1.0).eps(x, t) - prod.eps(x, t)  # = -grad E1
    good = ~violated.all(1)
    step = 1e-4 / eps_neg.flatten(1).norm(dim=1).clamp(min=1e-12)[:, None, None]
    assert torch.all(neg.energy(x - step * eps_neg, t)[good] > e_neg[good])


def test_inequality_examples():
    z = torch.zeros(2, 17, 3, dtype=torch.float64)
    z[0, 14:17, :] = torch.tensor([[2.0, 5.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.5]])  # |T| = 2, 5, 1.8
    z[1, 14:17, :] = torch.tensor([[3.0, 3.0, 3.0], [0.0, 1.0, 3.0], [0.0, 0.0, 0.0]])
    tb = thrust_bounds(1.9, 4.0)(z, torch.ones(2))
    assert tb.shape == (2, 6)
    np.testing.assert_array_equal((tb > 0).numpy(), [[False, False, True, False, True, False],
                                                     [False, False, False, False, False, True]])
    gb = gimbal(20.0)(z, torch.ones(2))  # angles 0, 0, 56 deg | 0, 18.4, 45 deg
    np.testing.assert_array_equal((gb > 0).numpy(), [[False, False, True], [False, False, True]])
    z[:, 0, :] = torch.tensor([1.0, 1.0, 0.0])
    z[:, 1, :] = torch.tensor([0.5, 3.0, 0.0])
    gs = glideslope(45.0)(z, torch.ones(2))
    np.testing.assert_array_equal((gs > 0).numpy(), [[False, True, False]] * 2)
    both = all_of(gimbal(20.0), max_time(2.0))
    assert both(z, torch.tensor([1.0, 3.0])).shape == (2, 4)
    assert both.name == "gimbal & max_time"
    per_sample = inequality(lambda z, t_f: z[:, 0, :, None] - 10)  # (N, K, 1) -> (N, K)
    assert per_sample(z, torch.ones(2)).shape == (2, 3)


def test_glideslope_energy_descends_to_the_cone():
    scaler = _scaler(4)
    z = np.zeros((1, 17, K))
    z[0, 0, :], z[0, 1, :] = 1.0, 2.0  # r_lateral = 2 > r_up / tan(30 deg)
    x = _encode(scaler, z, np.ones(1))
    e = ConstraintEnergy(glideslope(30.0), scaler)
    t = torch.zeros(1, dtype=torch.long)
    g0 = e.violation(x)
    x1 = x - 1e-3 * e.eps(x, t)
    assert torch.all(e.violation(x1) < g0)


# ---------------------------------------------------------------------------------------
# samplers
# ---------------------------------------------------------------------------------------

class _Gaussian(Energy):
    """The noised marginal of data N(mu, std^2 I) at level t, in the eps convention:
    p_t = N(sqrt(ab) mu, (ab std^2 + 1 - ab) I) and E = sigma_t * (-log p_t), so that
    eps = grad E is the exact noise prediction and -eps / sigma_t the exact score."""

    def __init__(self, mu, std, schedule):
        self.mu = torch.as_tensor(mu, dtype=torch.float64)
        self.std, self.schedule = std, schedule

    def energy(self, x, t):
        ab = self.schedule.alpha_bar[t].double()[:, None]
        var = ab * self.std**2 + 1 - ab
        return (1 - ab[:, 0]).sqrt() * ((x - ab.sqrt() * self.mu) ** 2 / (2 * var)).sum(1)


class _Quadratic(Energy):
    """E = k_n |x_n|^2 / 2 with a curvature per sample."""

    def __init__(self, k):
        self.k = k

    def energy(self, x, t):
        return 0.5 * self.k * x.pow(2).flatten(1).sum(1)


@pytest.mark.parametrize("kernel", [mala_step, hmc_step])
def test_metropolis_test_is_per_sample(kernel):
    n = 64
    k = torch.cat([torch.full((n // 2,), 1e-2), torch.full((n // 2,), 1e3)]).double()
    x = torch.randn(n, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    t, sigma = torch.zeros(n, dtype=torch.long), torch.ones(n, dtype=torch.float64)
    x_new, accepted, cache = kernel(_Quadratic(k), x, t, 0.1, sigma, torch.Generator().manual_seed(1),
                                    torch.ones_like(x))
    assert accepted[: n // 2].float().mean() > 0.9  # flat: nearly every proposal is accepted
    assert accepted[n // 2:].float().mean() < 0.1  # stiff: the same step overshoots, rejected
    moved = (x_new != x).any(1)
    assert torch.equal(moved, accepted)
    _close(cache[0], _Quadratic(k).energy(x_new, t))  # the cache follows the chain


TARGET_MEAN, TARGET_VAR = torch.tensor([-0.6, 0.4], dtype=torch.float64), 0.2


@pytest.mark.parametrize("sampler", [sample_ula, pytest.param(sample_mala, marks=pytest.mark.slow),
                                     pytest.param(sample_hmc, marks=pytest.mark.slow)])
def test_annealed_mcmc_samples_the_product_of_two_gaussians(sampler):
    """N(mu1, 0.5^2) x N(mu2, 1): precision 4 + 1 = 5, mean (4 mu1 + mu2) / 5. Reverse diffusion
    on the summed scores is biased (Du et al. 2023); annealed MCMC corrects it."""
    sched = cosine_schedule(100)
    prod = _Gaussian([-1.0, 0.5], 0.5, sched) + _Gaussian([1.0, 0.0], 1.0, sched)
    x = torch.randn(4000, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    stats = {}
    every = ddim_timesteps(sched.T, sched.T)
    out = sampler(prod, x, sched, every, generator=torch.Generator().manual_seed(1), mcmc_steps=10, step_size=2.0,
                  step_scale="beta", stats=stats)
    assert (out.mean(0) - TARGET_MEAN).abs().max() < 0.03
    assert ((out.var(0) - TARGET_VAR).abs() / TARGET_VAR).max() < 0.1
    reverse = sample_reverse(prod, x, sched, every, generator=torch.Generator().manual_seed(1), method="ddpm")
    assert (reverse.mean(0) - TARGET_MEAN).abs().max() > 2 * (out.mean(0) - TARGET_MEAN).abs().max()
    assert len(stats["levels"]) == 99 and stats["levels"][-1] == 0
    rates = torch.tensor(stats["accept_rate"])
    assert torch.all((rates >= 0) & (rates <= 1)) and 0.5 < stats["mean_accept"] <= 1.0
    assert stats["accept_per_sample"].shape == (4000,)


def test_samplers_on_a_composed_model_respect_inpaint_and_are_deterministic(models):
    m1, _, e1, _, _, _ = models
    n = 3
    cond = m1.condition(None, n).double()
    stc = ConstraintEnergy(stc_aoa(), m1.scaler, lam=10.0)
    energy = Negation(e1, ConstraintEnergy(stc_aoa(), m1.scaler, negate=True)) + 0.5 * stc
    mask = torch.zeros(N_CHANNELS, K, dtype=torch.bool)
    mask[:14, 0] = True
    values = torch.full((n, N_CHANNELS, K), 0.25, dtype=torch.float64)
    inpaint = lambda x: torch.where(mask, values, x)  # noqa: E731
    np.testing.assert_array_equal(free_entries(inpaint, values).numpy(), (~mask).expand(n, -1, -1).numpy())
    x = torch.randn(n, N_CHANNELS, K, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    seen = []
    four = ddim_timesteps(m1.schedule.T, 4)
    for sampler in (sample_ula, sample_mala, sample_hmc):
        runs = []
        for _ in range(2):
            stats = {}
            out = sampler(energy, x, m1.schedule, four, generator=torch.Generator().manual_seed(5),
                          inpaint=inpaint, callback=lambda i, xi: seen.append(xi[:, mask].eq(0.25).all()),
                          mcmc_steps=2, stats=stats)
            runs.append(out)
            assert torch.all(out[:, mask] == 0.25) and torch.isfinite(out).all()
            assert all(0.0 <= r <= 1.0 for r in stats["accept_rate"]) and stats["levels"] == [50, 25, 0]  # after the reverse steps 75 -> 50 -> 25 -> 0
        assert torch.equal(runs[0], runs[1])
    assert all(seen) and len(seen) == 3 * 2 * 4
    # reverse diffusion of the bare model energy is the model's own DDIM sampler
    five = ddim_timesteps(m1.schedule.T, 5)
    _close(sample_reverse(e1, x, m1.schedule, five, inpaint=inpaint),
           sample_ddim(m1.eps_fn(cond), x, m1.schedule, five, inpaint=inpaint))


@pytest.mark.parametrize("sampler", ["ddim", "ddpm", "reverse", "mala"])
def test_a_held_row_is_drawn_down_to_its_level_then_held_at_that_estimate(sampler):
    """samplers.HeldRow: above `below` the row moves with the draw; from the first x below it
    on it holds the row mean of the x_0 estimate at the last level >= below, through every
    reverse and MCMC step, and the sample ends with it."""
    sched = cosine_schedule(40)
    energy = _Quadratic(torch.tensor(0.7, dtype=torch.float64))
    held = HeldRow(row=1, below=20)
    x = torch.randn(5, 3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    levels = ddim_timesteps(sched.T, sched.T) if sampler == "ddpm" else ddim_timesteps(sched.T, 8)
    seen = {}  # level -> x at that level (the callback sees x after the step from level i)
    run = {"ddim": lambda **kw: sample_ddim(energy.eps, x, sched, levels, **kw),
           "ddpm": lambda **kw: sample_ddpm(energy.eps, x, sched, levels, **kw),
           "reverse": lambda **kw: sample_reverse(energy, x, sched, levels, **kw),
           "mala": lambda **kw: sample_mala(energy, x, sched, levels, mcmc_steps=3, step_size=0.5,
                                            generator=torch.Generator().manual_seed(2), **kw)}[sampler]
    nxt = dict(zip(levels, levels[1:]))
    out = run(held=held, callback=lambda i, xi: seen.__setitem__(nxt.get(i), xi.clone()))
    last_above = min(i for i in levels if i >= held.below)
    x_last = seen[last_above]
    value = held.estimate(x_last, energy.eps(x_last, torch.full((5,), last_above)), sched.alpha_bar[last_above].to(x), None)
    below = [i for i in seen if i is None or i < held.below]
    assert below and all(torch.equal(seen[i][:, 1], value.expand(5, 4)) for i in below)
    assert torch.equal(out[:, 1], value.expand(5, 4))
    assert (seen[last_above][:, 1].std(dim=1) > 0).all()  # not held above the level
    free = run(callback=None)  # without the hold the row ends elsewhere
    assert not torch.allclose(free[:, 1], out[:, 1])


def test_annealed_samplers_without_mcmc_are_ddim_and_ddpm():
    sched = cosine_schedule(30)
    energy = _Gaussian([1.0, -2.0], 0.3, sched) + _Gaussian([0.0, 0.0], 1.0, sched)
    x = torch.randn(8, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    six, every = ddim_timesteps(sched.T, 6), ddim_timesteps(sched.T, sched.T)
    _close(sample_mala(energy, x, sched, six, mcmc_steps=0, eta=0.0),
           sample_ddim(energy.eps, x, sched, six), rtol=1e-4, atol=1e-4)
    x32 = x.float()  # one update, one noise stream: the annealed loop's reverse step is samplers.ddim_step
    _close(sample_ula(energy, x32, sched, every, mcmc_steps=0, eta=1.0, generator=torch.Generator().manual_seed(1)),
           sample_reverse(energy, x32, sched, every, method="ddpm", generator=torch.Generator().manual_seed(1)),
           rtol=1e-4, atol=1e-4)


def test_step_sizes():
    sched = cosine_schedule(50)
    _close(mcmc_step_sizes(sched, 2.0, "beta"), 2.0 * sched.betas)
    _close(mcmc_step_sizes(sched, 0.5, "sigma2"), 0.5 * (1 - sched.alpha_bar))
    _close(mcmc_step_sizes(sched, 0.1, "constant"), torch.full((50,), 0.1))
    custom = torch.linspace(0, 1, 50)
    assert mcmc_step_sizes(sched, custom) is custom
    with pytest.raises(ValueError):
        mcmc_step_sizes(sched, 1.0, "nope")


STC_FIRST = {"op": "product", "terms": [{"energy": "stc_aoa"}, {"energy": "model", "weight": 0.7}]}


@pytest.mark.parametrize("spec", ["product:stc_aoa", "negation:stc_aoa", STC_FIRST])
def test_a_composition_with_the_stc_reuses_the_models_conditioned_pass(spec):
    """The shipped model simulates its states, so the STC is read at the conditioned model's
    x_0 estimate (OnEstimate), whose unguided eps the guided model term already computed:
    one network pass a step, not two (session 27), and the same energy and eps as before."""
    from trajdiffuser.compose import parse_spec
    from trajdiffuser.compose.spec import build
    from trajdiffuser.problem import StcAoa, sample_problem

    model = TrajDiffuser.load()
    problem = sample_problem(3, 0).replace(stc_aoa=StcAoa())
    energy = build(parse_spec(spec) if isinstance(spec, str) else spec, model, problem, 4, guidance=1.0).energy
    x = torch.randn(4, N_CHANNELS, model.K, generator=torch.Generator().manual_seed(0))
    t = torch.full((4,), 200)
    rows = []
    hook = model.net.backbone.register_forward_hook(lambda module, args, out: rows.append(args[0].shape[0]))
    try:
        e, eps = energy.energy_and_eps(x, t)
    finally:
        hook.remove()
    assert rows == [8]  # one guided pass: 4 conditioned rows and 4 unconditioned
    terms = energy.terms if isinstance(energy, Product) else [energy.e0, energy.e1]
    for term in terms:  # each evaluates the network on its own
        (term if isinstance(term, ModelEnergy) else term.model).shared = None
    e_ref, eps_ref = Energy.energy_and_eps(energy, x, t)  # and in one autograd graph
    assert torch.allclose(e, e_ref, rtol=1e-5, atol=1e-4)
    assert torch.allclose(eps, eps_ref, rtol=1e-4, atol=1e-5), (eps - eps_ref).abs().max()
