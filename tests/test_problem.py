"""Problem definition: validation (every bad input names its field), JSON, the paper's sampler,
and the up-front infeasibility verdict."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from trajdiffuser.dynamics import dcm_inertial_from_body
from trajdiffuser.errors import ProblemError, UserError
from trajdiffuser.feasibility import braking_height, conserved_roll_rate
from trajdiffuser.problem import (PAPER_DISTRIBUTION, Problem, StcAoa, euler_to_quaternion, problem_seed,
                                  sample_problem)

BASE = dict(r0=(3.0, 1.0, -1.5), v0=(-0.8, -0.3, -0.3), q0=(1.0, 0.0, 0.0, 0.0), omega0=(0.0, 0.1, -0.1),
            m_wet=3.5, m_dry=1.0, T_min=0.3, T_max=7.0, delta_max_deg=30.0)


def make(**changes) -> Problem:
    return Problem(**{**BASE, **changes})


def raises_field(field: str, **changes) -> ProblemError:
    with pytest.raises(ProblemError) as info:
        make(**changes)
    err = info.value
    assert err.field == field, f"error names {err.field!r}, expected {field!r}: {err}"
    assert field in str(err)
    return err


# ---------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------

def test_base_problem_is_valid():
    p = make()
    assert p.thrust_to_weight == pytest.approx(7.0 / 3.5)
    assert p.infeasibility_reason() is None
    assert isinstance(ProblemError("x", 1, "y"), UserError)


@pytest.mark.parametrize("field", ["m_wet", "m_dry", "T_min", "T_max", "delta_max_deg", "t_f_guess", "alpha_m"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_scalar(field, bad):
    err = raises_field(field, **{field: bad})
    assert "finite" in str(err)


@pytest.mark.parametrize("field,length", [("r0", 3), ("v0", 3), ("omega0", 3), ("v_f", 3), ("g", 3),
                                          ("r_T_B", 3), ("q0", 4)])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_in_vector(field, length, bad):
    vec = [0.0] * length
    vec[1] = bad
    err = raises_field(f"{field}[1]", **{field: tuple(vec)})
    assert "finite" in str(err)


@pytest.mark.parametrize("field,good_len", [("r0", 3), ("v0", 3), ("omega0", 3), ("v_f", 3), ("q0", 4)])
@pytest.mark.parametrize("delta", [-1, +1])
def test_wrong_vector_length(field, good_len, delta):
    vec = (1.0,) + (0.0,) * (good_len + delta - 1)
    err = raises_field(field, **{field: vec})
    assert str(good_len) in str(err)


@pytest.mark.parametrize("field", ["r0", "q0"])
@pytest.mark.parametrize("bad", ["abc", 1.0, None])
def test_vector_not_a_list(field, bad):
    raises_field(field, **{field: bad})


@pytest.mark.parametrize("q", [(1.0, 0.1, 0.0, 0.0), (0.5, 0.5, 0.5, 0.49), (0.0, 0.0, 0.0, 0.0), (2.0, 0, 0, 0)])
def test_non_unit_quaternion(q):
    err = raises_field("q0", q0=q)
    assert "unit" in str(err)


def test_nearly_unit_quaternion_is_accepted():
    make(q0=(1.0 + 1e-8, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("m_dry", [3.5, 4.0])
def test_m_dry_not_below_m_wet(m_dry):
    err = raises_field("m_dry", m_dry=m_dry)
    assert "m_wet" in str(err)


@pytest.mark.parametrize("T_min", [0.0, -1.0])
def test_T_min_positive(T_min):
    raises_field("T_min", T_min=T_min)


def test_T_min_above_T_max():
    err = raises_field("T_min", T_min=8.0, T_max=7.0)
    assert "T_max" in str(err)
    make(T_min=7.0, T_max=7.0)  # equal is allowed


@pytest.mark.parametrize("delta", [0.0, -5.0, 90.0001, 91.0])
def test_delta_max_out_of_range(delta):
    err = raises_field("delta_max_deg", delta_max_deg=delta)
    assert "90" in str(err)


@pytest.mark.parametrize("delta", [90.0, 1e-3, 45.0])
def test_delta_max_in_range(delta):
    assert make(delta_max_deg=delta).delta_max_deg == delta


@pytest.mark.parametrize("K", [2, 1, 0, -3, 2.5, 20.5, "20", True, None])
def test_bad_K(K):
    raises_field("K", K=K)


@pytest.mark.parametrize("K", [3, 20, np.int64(7)])
def test_good_K(K):
    p = make(K=K)
    assert p.K == int(K) and type(p.K) is int


def test_other_numeric_checks():
    raises_field("m_dry", m_dry=0.0)
    raises_field("t_f_guess", t_f_guess=0.0)
    raises_field("alpha_m", alpha_m=-0.1)
    raises_field("g", g=(0.0, 0.0, 0.0))
    raises_field("J_B", J_B=((1, 0, 0), (0, -1, 0), (0, 0, 1)))
    raises_field("m_wet", m_wet="3.5")


@pytest.mark.parametrize("stc,field", [(dict(V_alpha=0.0), "stc_aoa.V_alpha"),
                                       (dict(V_alpha=math.nan), "stc_aoa.V_alpha"),
                                       (dict(alpha_max_deg=0.0), "stc_aoa.alpha_max_deg"),
                                       (dict(alpha_max_deg=90.0), "stc_aoa.alpha_max_deg")])
def test_bad_stc(stc, field):
    with pytest.raises(ProblemError) as info:
        StcAoa(**stc)
    assert info.value.field == field


def test_unknown_key_suggests_the_field():
    d = make().to_dict()
    d["T_mx"] = d.pop("T_max")
    with pytest.raises(ProblemError) as info:
        Problem.from_dict(d)
    msg = str(info.value)
    assert "T_mx" in msg and "did you mean 'T_max'" in msg


def test_unknown_stc_key():
    d = make(stc_aoa=StcAoa()).to_dict()
    d["stc_aoa"]["V_alfa"] = d["stc_aoa"].pop("V_alpha")
    with pytest.raises(ProblemError) as info:
        Problem.from_dict(d)
    assert "V_alfa" in str(info.value) and "V_alpha" in str(info.value)


@pytest.mark.parametrize("key", ["r0", "v0", "q0", "omega0", "m_wet", "m_dry", "T_min", "T_max", "delta_max_deg"])
def test_missing_required_key(key):
    d = make().to_dict()
    del d[key]
    with pytest.raises(ProblemError) as info:
        Problem.from_dict(d)
    assert info.value.field == key and "required" in str(info.value)


def test_optional_keys_may_be_missing():
    d = {k: v for k, v in make().to_dict().items() if k in BASE}
    assert Problem.from_dict(d) == make()


def test_bad_json_and_bad_root(tmp_path):
    with pytest.raises(UserError, match="JSON"):
        Problem.from_json("{not json")
    with pytest.raises(UserError):
        Problem.from_json("[1, 2, 3]")
    with pytest.raises(UserError) as info:
        Problem.load(tmp_path / "nope.json")
    assert "nope.json" in str(info.value)


# ---------------------------------------------------------------------------------------
# JSON round trip
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("stc", [None, StcAoa(), StcAoa(V_alpha=1.5, alpha_max_deg=20.0)])
def test_json_round_trip(stc, tmp_path):
    p = sample_problem(7, 3).replace(stc_aoa=stc, K=15, v_f=(-0.2, 0.01, 0.0))
    back = Problem.from_json(p.to_json())
    assert back == p
    assert back.stc_aoa == stc
    assert Problem.from_json(p.to_json(indent=None)) == p
    path = tmp_path / "p.json"
    path.write_text(p.to_json())
    assert Problem.load(path) == p


def test_stc_as_dict_in_constructor():
    p = make(stc_aoa={"V_alpha": 1.0, "alpha_max_deg": 5.0})
    assert p.stc_aoa == StcAoa(1.0, 5.0)


def test_problem_is_immutable_and_hashable_fields():
    p = make()
    with pytest.raises(Exception):
        p.T_max = 1.0  # type: ignore[misc]
    assert isinstance(p.r0, tuple) and isinstance(p.J_B[0], tuple)


# ---------------------------------------------------------------------------------------
# the paper's sampler
# ---------------------------------------------------------------------------------------

def test_sample_alone_equals_sample_in_a_loop():
    loop = [sample_problem(5, i) for i in range(8)]
    for i in (0, 3, 7):
        assert sample_problem(5, i) == loop[i]
    assert sample_problem(5, 3).to_json() == loop[3].to_json()


@pytest.mark.parametrize("seed", [0, 1, 12345])
@pytest.mark.parametrize("i", [0, 1, 6])
def test_problem_seed_is_spawned_child(seed, i):
    child = np.random.SeedSequence(seed).spawn(10)[i]
    assert np.array_equal(problem_seed(seed, i).generate_state(8), child.generate_state(8))
    # and the first draws of the sampler come from that child's stream: r0 = (U[1,4], U[-2,2] x 2)
    rng = np.random.default_rng(child)
    expected_r0 = (rng.uniform(1.0, 4.0), *rng.uniform(-2.0, 2.0, 2))
    assert sample_problem(seed, i).r0 == pytest.approx(expected_r0, abs=0, rel=0)


def test_different_seeds_and_indices_differ():
    problems = [sample_problem(s, i) for s in (0, 1, 2) for i in range(5)]
    jsons = {p.to_json() for p in problems}
    assert len(jsons) == len(problems)


def test_negative_index():
    with pytest.raises(ProblemError):
        problem_seed(0, -1)


def test_sampled_fields_in_paper_ranges():
    d = PAPER_DISTRIBUTION
    max_tilt = math.degrees(math.acos(math.cos(math.radians(30.0)) ** 2))  # two 30 deg rotations: 41.41 deg
    tilts = []
    for i in range(300):
        p = sample_problem(3, i)
        lo, hi = d.r_up
        assert lo <= p.r0[0] <= hi
        assert all(d.r_lateral[0] <= c <= d.r_lateral[1] for c in p.r0[1:])
        assert d.v_up[0] <= p.v0[0] <= d.v_up[1]
        assert all(d.v_lateral[0] <= c <= d.v_lateral[1] for c in p.v0[1:])
        assert p.omega0[0] == 0.0  # no rate about the up axis
        assert all(abs(math.degrees(w)) <= 20.0 for w in p.omega0[1:])
        assert d.m_wet[0] <= p.m_wet <= d.m_wet[1]
        assert d.m_dry[0] <= p.m_dry <= d.m_dry[1]
        assert d.delta_max_deg[0] <= p.delta_max_deg <= d.delta_max_deg[1]
        assert d.T_max[0] <= p.T_max <= d.T_max[1]
        assert d.T_min[0] <= p.T_min <= d.T_min[1]
        q = np.array(p.q0)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        e1_inertial = dcm_inertial_from_body(q) @ np.array([1.0, 0.0, 0.0])
        tilt = math.degrees(math.acos(min(1.0, e1_inertial[0])))
        assert tilt <= max_tilt + 1e-9
        tilts.append(tilt)
        # defaults untouched by the sampler
        assert p.K == 20 and p.v_f == (-0.1, 0.0, 0.0) and p.g == (-1.0, 0.0, 0.0) and p.stc_aoa is None
    assert max(tilts) > 25.0  # the range is actually used


def test_euler_to_quaternion():
    assert euler_to_quaternion(0.0, 0.0, 0.0) == (1.0, 0.0, 0.0, 0.0)
    a = 0.4
    q = np.array(euler_to_quaternion(0.0, a, 0.0))
    assert q == pytest.approx([math.cos(a / 2), 0.0, math.sin(a / 2), 0.0])
    q = np.array(euler_to_quaternion(a, 0.0, 0.0))
    assert q == pytest.approx([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])
    # intrinsic theta about e2 then phi about the new e3: body e1 = Ry(theta) Rz(phi) e1
    th, ph = 0.3, -0.5
    C = dcm_inertial_from_body(np.array(euler_to_quaternion(0.0, th, ph)))
    expected = np.array([math.cos(th) * math.cos(ph), math.sin(ph), -math.sin(th) * math.cos(ph)])
    assert C[:, 0] == pytest.approx(expected, abs=1e-12)


# ---------------------------------------------------------------------------------------
# infeasible before any solve
# ---------------------------------------------------------------------------------------

def test_thrust_to_weight_below_one_is_infeasible_fast():
    from trajdiffuser.optimizer import solve

    p = make(T_max=3.0, m_wet=3.5, T_min=0.3)  # T/W = 0.857
    assert p.thrust_to_weight < 1.0
    solve(p)  # warm-up: imports, caches
    t0 = time.perf_counter()
    r = solve(p)
    elapsed = time.perf_counter() - t0
    assert r.status == "infeasible"
    assert r.converged is False
    assert r.trajectory is None and math.isnan(r.t_f)
    assert "thrust-to-weight" in r.reason
    assert elapsed < 0.010, f"infeasibility verdict took {elapsed * 1e3:.2f} ms"


def test_a_roll_rate_about_the_thrust_axis_is_infeasible_fast():
    """The thrust's torque has no component along r_T (body e1) and J is symmetric about it,
    so the roll rate is conserved and omega_f = 0 needs omega0[0] = 0. Unconditional samples
    of the model carry a roll rate of ~1e-3 rad/s, and SCvx then stalled for 50 iterations."""
    from trajdiffuser.optimizer import solve

    p = make(omega0=(1e-3, 0.1, -0.1))
    assert conserved_roll_rate(p) == pytest.approx(-1e-3)  # r_T points along -e1
    r = solve(p)
    assert r.status == "infeasible" and "thrust axis" in r.reason
    t0 = time.perf_counter()
    solve(p)
    assert time.perf_counter() - t0 < 0.010
    assert make(omega0=(1e-7, 0.1, -0.1)).infeasibility_reason() is None  # within SCvx's tolerances


def test_the_roll_rate_check_needs_an_inertia_symmetric_about_the_thrust_axis():
    asymmetric = make(omega0=(1e-3, 0.1, -0.1), J_B=((0.01, 0, 0), (0, 0.02, 0), (0, 0, 0.01)))
    assert conserved_roll_rate(asymmetric) is None  # (J2 - J3) w2 w3 changes it: no verdict
    assert asymmetric.infeasibility_reason() is None
    tilted_arm = make(omega0=(1e-3, 0.0, 0.0), r_T_B=(-0.01, 0.01, 0.0))
    assert conserved_roll_rate(tilted_arm) == pytest.approx(-1e-3 / math.sqrt(2))  # J isotropic: any axis


def test_a_vehicle_that_cannot_brake_before_the_ground_is_infeasible_fast():
    from trajdiffuser.optimizer import solve

    p = make(r0=(1.0, 0.5, 0.5), v0=(-1.0, -0.3, -0.3), m_wet=4.5, T_max=4.8)  # T/W 1.07, 1 high, sinking 1/s
    assert braking_height(p) < 0
    r = solve(p)
    assert r.status == "infeasible" and "cannot brake" in r.reason and r.iterations == 0
    t0 = time.perf_counter()
    solve(p)
    assert time.perf_counter() - t0 < 0.010
    assert braking_height(p.replace(r0=(8.0, 0.5, 0.5))) > 0  # higher up it can (stops in ~6.5)
    assert braking_height(p.replace(v0=(0.2, 0.0, 0.0))) is None  # rising: no verdict


def test_braking_height_is_what_full_thrust_straight_up_reaches():
    """The bound is attained by the best braking: full thrust along 'up' with the mass burning
    at alpha_m T_max, integrated here independently of the closed form."""
    from scipy.integrate import solve_ivp

    p = make(r0=(2.0, 0.0, 0.0), v0=(-1.0, 0.0, 0.0), m_wet=4.0, T_max=4.6, alpha_m=0.05)
    g = 1.0

    def rhs(t, y):  # altitude, vertical speed, mass
        return [y[1], p.T_max / y[2] - g, -p.alpha_m * p.T_max]

    reach_vf = lambda t, y: y[1] - p.v_f[0]  # noqa: E731
    reach_vf.terminal = True
    sol = solve_ivp(rhs, (0.0, 100.0), [p.r0[0], p.v0[0], p.m_wet], events=reach_vf, rtol=1e-11, atol=1e-12)
    assert braking_height(p) == pytest.approx(sol.y_events[0][0][0], abs=1e-8)
    # constant mass: the textbook stopping distance
    still = p.replace(alpha_m=0.0)
    a = still.T_max / still.m_wet - g
    assert braking_height(still) == pytest.approx(2.0 - (1.0 - 0.01) / (2 * a), abs=1e-12)
