"""The 6-DoF equations of motion in torch: the simulation of a trajectory's states from its
thrust (torch_dynamics.rollout) against its torch-operations reference and the optimizer's
propagation, value and gradient."""

import numpy as np
import pytest
import torch

from trajdiffuser.optimizer import solve
from trajdiffuser.optimizer.discretize import DEFAULT_SUBSTEPS, node_defects
from trajdiffuser.problem import sample_problem
from trajdiffuser.torch_dynamics import Dynamics6DoF, residuals, rollout, rollout_reference


@pytest.fixture(scope="module")
def solved():
    problem = sample_problem(3, 1)
    solution = solve(problem)
    assert solution.converged
    return problem, solution.trajectory.z, solution.t_f


def test_rollout_inverts_the_residuals_and_its_intervals_follow_the_dynamics(solved):
    problem, z, t_f = solved
    f = Dynamics6DoF(problem)
    zt, tt = torch.tensor(z)[None], torch.tensor([t_f], dtype=torch.float64)
    d = residuals(zt, tt, f, DEFAULT_SUBSTEPS)
    # an optimal trajectory follows its dynamics: residuals at the solver's tolerance
    assert d[0, :14, 1:-1].abs().max() < 1e-5 and d[0, 13, -1].abs() < 1e-5
    np.testing.assert_allclose(rollout(d, tt, f, DEFAULT_SUBSTEPS)[0].numpy(), z, rtol=0, atol=1e-12)
    # with the residuals zeroed the states are the thrust's simulation: every interval but the
    # last follows the optimizer's own propagation exactly, and the final conditions are kept
    d0 = d.clone()
    d0[:, :14, 1:-1] = 0
    d0[:, 13, -1] = 0
    sim = rollout(d0, tt, f, DEFAULT_SUBSTEPS)[0].numpy()
    defects = node_defects(sim, t_f, problem)
    assert np.abs(defects[:-1]).max() < 1e-13
    np.testing.assert_array_equal(sim[:13, -1], z[:13, -1])
    assert np.abs(sim - z).max() < 1e-4  # and the optimum is its own simulation, to the tolerance


def test_rollout_kernel_matches_its_torch_reference_in_value_and_gradient(solved):
    problem, z, t_f = solved
    f = Dynamics6DoF(problem)
    rng = np.random.default_rng(0)
    zs = np.stack([z, z + 0.02 * rng.standard_normal(z.shape)])
    tt = torch.tensor([t_f, 1.1 * t_f], dtype=torch.float64)
    d = residuals(torch.tensor(zs), tt, f, 3) + 1e-3 * torch.tensor(rng.standard_normal(zs.shape))
    weights = torch.tensor(rng.standard_normal(zs.shape))
    grads = []
    for fn in (rollout, rollout_reference):
        x, t = d.clone().requires_grad_(True), tt.clone().requires_grad_(True)
        out = fn(x, t, f, 3)
        (out * weights).sum().backward()
        grads.append((out.detach(), x.grad, t.grad))
    for a, b in zip(*grads):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-9, atol=1e-11)
    assert grads[0][1].abs().sum() > 0 and grads[0][2].abs().sum() > 0


def test_vehicle_constants_round_trip(solved):
    problem = solved[0]
    f = Dynamics6DoF(problem)
    g = Dynamics6DoF.from_constants(f.constants())
    for name in ("g", "r_T", "J", "J_inv"):
        assert torch.equal(getattr(f, name), getattr(g, name))
    assert f.alpha_m == g.alpha_m
    with pytest.raises(ValueError, match="16 numbers"):
        Dynamics6DoF.from_constants(np.zeros(5))
