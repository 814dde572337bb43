"""C-TrajDiffuser's experiments (paper Secs. "State-Triggered Constraint Enforcement using
Compositional Diffusion" and "Including Drag using Compositional Diffusion"), with the
paper's numbers beside ours. All metrics are in physical (non-dimensional problem) units.

* stc:      the velocity-triggered angle-of-attack STC violated at how many of 50 x 20 nodes,
            for unconditional samples from the same x_T: TrajDiffuser alone, product,
            negation, and product + annealed MCMC; with each set's dynamics violation.
* warm:     SCvx with the STC enabled on held-out problems, warm-started from composed samples
            vs uncomposed samples vs cold: convergence and iterations.
* bound:    the composition error bound of the paper's Eq. (24) from this project's own variances, for
            T = 200, 400, 600, 800.
* drag:     TrajDiffuser alone vs its product with the 3-DoF drag model: horizontal distance
            and speed (paper Figures drag and dragvel).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..layout import Trajectory
from ..optimizer import solve
from ..problem import StcAoa, sample_problem
from ..sampling_plan import REVERSE_STEPS, resolve_plan
from ..threads import limited
from .metrics import node_defects
from .paper import problem_from_sample

PAPER_STC_PERCENT = {"alone": 15.8, "product": 12.7, "negation": 0.6}
BOUND_T = (200, 400, 600, 800)
HELDOUT_SEED = 2
STRESS_V_ALPHA = 1.5


def stc_violated(z: np.ndarray, stc: StcAoa = StcAoa()) -> np.ndarray:
    """(N, K) bool: nodes where the velocity-triggered AoA constraint is violated."""
    from ..compose import stc_aoa_violation

    with torch.no_grad():
        g = stc_aoa_violation(torch.as_tensor(z, dtype=torch.float64), stc.V_alpha, stc.alpha_max_deg)
    return g.numpy() > 0


def dynamics_violation(z: np.ndarray, t_f: np.ndarray) -> dict[str, float | None]:
    """Mean and median over samples and intervals of |x_{k+1} - F(x_k, u; t_f)| (all 14 states),
    each sample's own initial state and the paper's constants; invalid samples are counted."""
    norms, invalid = [], 0
    for zi, ti in zip(z, t_f):
        try:
            d = node_defects(zi, float(ti), problem_from_sample(zi))
        except Exception:  # a sample whose node 0 is not a valid problem (m <= m_dry, ...)
            invalid += 1
            continue
        n = np.linalg.norm(d, axis=1)
        if not np.all(np.isfinite(n)):
            invalid += 1
            continue
        norms.append(n)
    if not norms:
        return {"mean": None, "median": None, "invalid": invalid}
    flat = np.concatenate(norms)
    return {"mean": float(flat.mean()), "median": float(np.median(flat)), "invalid": invalid}


# ---------------------------------------------------------------------------------------
# STC violation of composed samples
# ---------------------------------------------------------------------------------------

def stc_specs(stc: StcAoa = StcAoa()) -> dict[str, dict[str, Any]]:
    """Product and negation of TrajDiffuser with the STC energy (paper lambda 10, alpha 1.3 / 0.3)."""
    leaf = {"energy": "stc_aoa", "V_alpha": stc.V_alpha, "alpha_max_deg": stc.alpha_max_deg}
    return {"product": {"op": "product", "terms": [{"energy": "model"}, leaf]},
            "negation": {"op": "negation", "alpha0": 1.3, "alpha1": 0.3, "terms": [{"energy": "model"}, leaf]}}


def stc_experiment(model, n: int = 50, seed: int = 0, reverse=None, mcmc=None, stc: StcAoa = StcAoa()
                   ) -> dict[str, Any]:
    """The paper's STC table: the same x_T for every set (same seed)."""
    from ..compose import SamplerSettings, build, sample_composed

    reverse = reverse or SamplerSettings("reverse", method="ddpm")
    mcmc = mcmc or SamplerSettings("mala", steps=100, mcmc_steps=4)
    specs = stc_specs(stc)
    sets = {"alone": ({"energy": "model"}, reverse), "product": (specs["product"], reverse),
            "negation": (specs["negation"], reverse), "product_mcmc": (specs["product"], mcmc),
            "negation_mcmc": (specs["negation"], mcmc)}
    rows, samples = {}, {}
    for name, (spec, sampling) in sets.items():
        energy = build(spec, model, None, n).energy
        out = sample_composed(model, energy, None, n, sampling, seed=seed)
        violated = stc_violated(out.z, stc)
        rows[name] = {"violation_percent": 100.0 * float(violated.mean()), "violated_nodes": int(violated.sum()),
                      "nodes": int(violated.size), "dynamics_violation": dynamics_violation(out.z, out.t_f),
                      "wall_s": out.wall_s, "sampling": sampling.to_dict(model),
                      "mean_accept": out.stats.get("mean_accept"),
                      "paper_percent": PAPER_STC_PERCENT.get(name)}
        samples[name] = (out.z, violated)
    base = rows["alone"]["dynamics_violation"]["mean"]
    for row in rows.values():
        mean = row["dynamics_violation"]["mean"]
        row["dynamics_ratio_to_alone"] = mean / base if mean is not None and base else None
    return {"n": n, "seed": seed, "V_alpha": stc.V_alpha, "alpha_max_deg": stc.alpha_max_deg, "rows": rows,
            "_samples": samples}


STC_SET_TITLES = {"alone": "TrajDiffuser alone", "product": "product with the STC", "negation": "negation of the STC",
                  "product_mcmc": "product, annealed MCMC", "negation_mcmc": "negation, annealed MCMC"}


def plot_stc(samples: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, stc: StcAoa | None = None) -> Path:
    """Altitude vs horizontal distance of every sample, violated nodes marked (paper Figs. 11-13);
    with `stc`, also the nodes where it is triggered (|v| > V_alpha) and satisfied. One legend per panel."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4 * len(samples), 4.4), dpi=100, layout="constrained")
    axes = fig.subplots(1, len(samples), sharey=True, squeeze=False)[0]
    for ax, (name, (z, violated)) in zip(axes, samples.items()):
        lateral = np.linalg.norm(z[:, 1:3, :], axis=1)
        for i in range(len(z)):
            ax.plot(lateral[i], z[i, 0], color="0.7", lw=0.6, label=f"sample ({len(z)} in all)" if i == 0 else None)
        if stc is not None:
            ok = (np.linalg.norm(z[:, 3:6, :], axis=1) > stc.V_alpha) & ~violated
            ax.scatter(lateral[ok], z[:, 0, :][ok], s=14, facecolors="none", edgecolors="tab:blue", lw=0.8, zorder=2,
                       label=f"STC triggered (|v| > {stc.V_alpha:g}) and satisfied: {int(ok.sum())} nodes")
        what = f"angle of attack > {stc.alpha_max_deg:g} deg" if stc is not None else "violated"
        ax.scatter(lateral[violated], z[:, 0, :][violated], s=8, color="tab:red", zorder=3,
                   label=f"STC violated ({what}): {int(violated.sum())} nodes")
        ax.set_title(f"{STC_SET_TITLES.get(name, name)}: {100 * violated.mean():.1f} % of nodes violate", fontsize=10)
        ax.set_xlabel("horizontal distance |r_2,3|")
        ax.grid(True, alpha=0.25)
        ax.legend(fontsize=7, loc="upper left", framealpha=0.85)
    axes[0].set_ylabel("altitude r_up")
    if stc is not None:
        fig.suptitle(f"Velocity-triggered angle-of-attack STC, V_alpha = {stc.V_alpha:g}, "
                     f"alpha_max = {stc.alpha_max_deg:g} deg", fontsize=11)
    fig.savefig(path)
    return path


# ---------------------------------------------------------------------------------------
# STC-enabled SCvx warm-started from composed samples
# ---------------------------------------------------------------------------------------

def stc_warm_start(model, n_problems: int = 20, seed: int = HELDOUT_SEED, samples: int = 8,
                   specs: tuple[str, ...] = ("negation:stc_aoa", "product:stc_aoa"), sampling=None,
                   stc: StcAoa = StcAoa()) -> dict[str, Any]:
    """Held-out problems with the STC enabled; per start kind, the best-ranked of `samples`
    samples warm-starts SCvx once (no fallback), cold is the optimizer alone. The composed
    energies take the STC's parameters from the problem. `triggered_fraction`: the share of
    nodes of the cold solutions where the STC is triggered (|v| > V_alpha)."""
    from ..compose import SamplerSettings, build, parse_spec, sample_composed
    from ..guidance import warm_start_score

    sampling = sampling or SamplerSettings("reverse", steps=REVERSE_STEPS)
    plan = resolve_plan(model, sampling=sampling)  # conditioned: the model's term guided as a draw's
    problems = [p.replace(stc_aoa=stc) for p in (sample_problem(seed, i) for i in range(n_problems))
                if p.infeasibility_reason() is None]
    kinds = {"cold": None, "uncomposed": {"energy": "model"}, **{s: parse_spec(s) for s in specs}}
    per_kind: dict[str, list[dict[str, Any]]] = {k: [] for k in kinds}
    for i, problem in enumerate(problems):
        for kind, spec in kinds.items():
            t0 = time.perf_counter()
            guess = None
            if spec is not None:
                energy = build(spec, model, problem, samples, guidance=plan.guidance).energy
                out = sample_composed(model, energy, problem, samples, plan, seed=i)
                scores = [warm_start_score(problem, z, t) for z, t in zip(out.z, out.t_f)]
                best = int(np.argmin(scores))
                guess = Trajectory(out.z[best], float(out.t_f[best]))
            r = solve(problem, warm_start=guess)
            per_kind[kind].append({"status": r.status, "converged": r.converged, "iterations": r.iterations,
                                   "t_f": r.t_f if r.converged else None, "wall_s": time.perf_counter() - t0,
                                   "z": r.trajectory.z if r.converged else None})
    summary = {}
    for kind, rows in per_kind.items():
        conv = [r for r in rows if r["converged"]]
        summary[kind] = {"converged": len(conv), "n": len(rows),
                         "converged_rate": len(conv) / len(rows) if rows else None,
                         "iterations_median": float(np.median([r["iterations"] for r in conv])) if conv else None,
                         "iterations_mean": float(np.mean([r["iterations"] for r in conv])) if conv else None,
                         "wall_median_s": float(np.median([r["wall_s"] for r in rows])) if rows else None}
    triggered = [np.linalg.norm(r["z"][3:6], axis=0) > stc.V_alpha for r in per_kind["cold"] if r["converged"]]
    for rows in per_kind.values():
        for r in rows:
            r.pop("z", None)
    both = [j for j in range(len(problems)) if all(per_kind[k][j]["converged"] for k in kinds)]
    paired = {k: float(np.median([per_kind[k][j]["iterations"] for j in both])) if both else None for k in kinds}
    return {"seed": seed, "V_alpha": stc.V_alpha, "n_problems": len(problems), "samples": samples,
            "sampling": sampling.to_dict(model), "summary": summary, "paired_iterations_median": paired,
            "n_paired": len(both), "triggered_fraction": float(np.mean(triggered)) if triggered else None}


# ---------------------------------------------------------------------------------------
# the composition error bound (the paper's Eq. (24))
# ---------------------------------------------------------------------------------------

def error_bound(trace_var_x0: float, trace_var_q0: float, d: int, T: int, N: int = 2) -> np.ndarray:
    """Per-step terms of the paper's Eq. (24) for a cosine schedule of T steps, t = 1..T:
    1/(1 - ab_t) ((N-1) sqrt(ab_t Tr Var(x0) + (1 - ab_t) d) + N sqrt(ab_t) sqrt(2 Tr Var_q0(x0)))."""
    from ..diffusion.schedule import cosine_schedule

    ab = cosine_schedule(T).alpha_bar.double().numpy()
    return ((N - 1) * np.sqrt(ab * trace_var_x0 + (1 - ab) * d)
            + N * np.sqrt(ab) * math.sqrt(2 * trace_var_q0)) / (1 - ab)


def bound_experiment(model, data: str | Path | None, n: int = 50, seed: int = 0) -> dict[str, Any]:
    """Tr Var(x0) from n optimizer trajectories, Tr Var_q0(x0) from n TrajDiffuser samples, both
    in the model's scaled space (where the diffusion runs); d = the image size, and the paper's
    d = 2 for comparison."""
    from ..dataset import TrajectoryStore

    if data is not None:
        rec = TrajectoryStore.open(data).read("converged", fields=["z", "t_f"])
        z_opt, t_opt = rec["z"][:n], rec["t_f"][:n]
    else:  # no store at hand: solve n problems of the held-out seed
        sols = [solve(sample_problem(HELDOUT_SEED, i)) for i in range(2 * n)]
        sols = [s for s in sols if s.converged][:n]
        z_opt, t_opt = np.stack([s.trajectory.z for s in sols]), np.array([s.t_f for s in sols])
    x_opt = model.scaler.encode(z_opt, t_opt).double().numpy()
    s = model.sample(None, n=n, seed=seed)
    x_gen = model.scaler.encode(s.z, s.t_f).double().numpy()
    tr_x0 = float(x_opt.reshape(len(x_opt), -1).var(axis=0).sum())
    tr_q0 = float(x_gen.reshape(len(x_gen), -1).var(axis=0).sum())
    d = int(np.prod(x_opt.shape[1:]))
    rows = []
    for T in BOUND_T:
        rows.append({"T": T, "bound": float(error_bound(tr_x0, tr_q0, d, T).sum()),
                     "bound_paper_d2": float(error_bound(tr_x0, tr_q0, 2, T).sum())})
    return {"n_optimizer": len(x_opt), "n_samples": n, "trace_var_x0": tr_x0, "trace_var_q0": tr_q0,
            "d": d, "N": 2, "rows": rows}


def plot_bound(report: dict[str, Any], path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    for T in BOUND_T:
        terms = error_bound(report["trace_var_x0"], report["trace_var_q0"], report["d"], T)
        ax.plot(np.arange(1, T + 1), terms, label=f"T = {T} (sum {terms.sum():.3g})")
    ax.set_yscale("log")
    ax.set_xlabel("diffusion step t")
    ax.set_ylabel("per-step bound on |eps_prod - eps~_prod|")
    ax.set_title("Composition error bound (paper Eq. 24), N = 2")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.savefig(path)
    return path


# ---------------------------------------------------------------------------------------
# drag
# ---------------------------------------------------------------------------------------

def drag_metrics(z: np.ndarray) -> dict[str, float]:
    """Mean over samples of the largest horizontal distance from the pad, the horizontal path
    length, and the largest speed and horizontal speed."""
    lateral = np.linalg.norm(z[:, 1:3, :], axis=1)
    path = np.linalg.norm(np.diff(z[:, 1:3, :], axis=2), axis=1).sum(axis=1)
    speed = np.linalg.norm(z[:, 3:6, :], axis=1)
    h_speed = np.linalg.norm(z[:, 4:6, :], axis=1)
    return {"max_horizontal_distance": float(lateral.max(axis=1).mean()),
            "horizontal_path_length": float(path.mean()), "max_speed": float(speed.max(axis=1).mean()),
            "max_horizontal_speed": float(h_speed.max(axis=1).mean())}


def drag_experiment(model, n: int = 50, seed: int = 0, sampling=None, drag_model=None) -> dict[str, Any]:
    from ..compose import SamplerSettings, build, parse_spec, sample_composed

    sampling = sampling or SamplerSettings("reverse", method="ddpm")
    out = {}
    for name, spec in (("alone", {"energy": "model"}), ("product_drag", parse_spec("product:drag"))):
        comp = build(spec, model, None, n, drag_model=drag_model)
        s = sample_composed(model, comp.energy, None, n, sampling, seed=seed)
        out[name] = {"metrics": drag_metrics(s.z), "dynamics_violation": dynamics_violation(s.z, s.t_f),
                     "wall_s": s.wall_s, "_z": s.z, "_t_f": s.t_f}
    change = {k: out["product_drag"]["metrics"][k] / v - 1 for k, v in out["alone"]["metrics"].items() if v}
    return {"n": n, "seed": seed, "sampling": sampling.to_dict(model), "alone": out["alone"],
            "product_drag": out["product_drag"], "relative_change": change}


def plot_drag(report: dict[str, Any], out_dir: Path) -> list[Path]:
    """Positions and speeds, alone vs composed with drag (paper Figures drag and dragvel)."""
    from matplotlib.figure import Figure

    paths = []
    sets = {"TrajDiffuser": report["alone"], "C-TrajDiffuser (x drag)": report["product_drag"]}
    fig = Figure(figsize=(10, 4.5), dpi=100, layout="constrained")
    axes = fig.subplots(1, 2, subplot_kw={"projection": "3d"})
    for ax, (name, r) in zip(axes, sets.items()):
        for z in r["_z"]:
            ax.plot(z[1], z[2], z[0], lw=0.7)
        ax.set_title(f"{name}: {len(r['_z'])} samples, one colour each")
        ax.set_xlabel("r_2")
        ax.set_ylabel("r_3")
        ax.set_zlabel("r_up")
    paths.append(out_dir / "drag_positions.png")
    fig.savefig(paths[-1])
    fig = Figure(figsize=(10, 4), dpi=100, layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (name, r) in zip(axes, sets.items()):
        for z, t_f in zip(r["_z"], r["_t_f"]):
            ax.plot(np.linspace(0, t_f, z.shape[1]), np.linalg.norm(z[3:6], axis=0), lw=0.7)
        ax.set_title(f"{name}: mean max speed {r['metrics']['max_speed']:.2f}")
        ax.set_xlabel("time")
    axes[0].set_ylabel("speed |v|")
    paths.append(out_dir / "drag_velocity.png")
    fig.savefig(paths[-1])
    return paths


# ---------------------------------------------------------------------------------------
# all of it
# ---------------------------------------------------------------------------------------

# MCMC of the full budget: 100 levels x 8 MALA steps. 4 steps per level left 1.2 % of the nodes
# violating the STC with the retrained model (0.7 % with the first one); 8 steps, at twice the
# sampling time, 0.5 % (docs/journal.md).
BUDGETS = {
    "small": {"n": 8, "reverse_steps": 10, "reverse_method": "ddim", "mcmc_levels": 10, "mcmc_steps": 4,
              "warm_problems": 2, "warm_samples": 2},
    "full": {"n": 50, "reverse_steps": None, "reverse_method": "ddpm", "mcmc_levels": 100, "mcmc_steps": 8,
             "warm_problems": 30, "warm_samples": 8},
}


@limited()
def evaluate_compose(model, out_dir: str | Path, budget: str = "full", data: str | Path | None = None,
                     seed: int = 0, drag_model=None, mcmc=None, progress=None) -> dict[str, Any]:
    """Every experiment above; writes DIR/compose.json and the figures; returns the report."""
    from ..compose import SamplerSettings
    from ..jsonio import dumps

    if budget not in BUDGETS:
        raise ValueError(f"budget '{budget}' is not known (allowed: {', '.join(BUDGETS)})")
    b = BUDGETS[budget]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    reverse = SamplerSettings("reverse", steps=b["reverse_steps"], method=b["reverse_method"])
    mcmc = mcmc or SamplerSettings("mala", steps=b["mcmc_levels"], mcmc_steps=b["mcmc_steps"])
    tick = progress or (lambda label: None)
    stc = stc_experiment(model, n=b["n"], seed=seed, reverse=reverse, mcmc=mcmc)
    plot_stc(stc.pop("_samples"), out / "stc_violation.png", StcAoa(stc["V_alpha"], stc["alpha_max_deg"]))
    # the paper's V_alpha = 2 is rarely triggered by this model's samples; a lower trigger speed
    # makes the base model violate about as often as the paper's did
    stress = stc_experiment(model, n=b["n"], seed=seed, reverse=reverse, mcmc=mcmc, stc=StcAoa(V_alpha=STRESS_V_ALPHA))
    plot_stc(stress.pop("_samples"), out / "stc_violation_stress.png", StcAoa(stress["V_alpha"], stress["alpha_max_deg"]))
    tick("STC violation")
    warm = stc_warm_start(model, n_problems=b["warm_problems"], samples=b["warm_samples"])
    warm_stress = stc_warm_start(model, n_problems=b["warm_problems"], samples=b["warm_samples"],
                                 stc=StcAoa(V_alpha=STRESS_V_ALPHA))
    tick("STC warm starts")
    bound = bound_experiment(model, data, n=b["n"], seed=seed)
    plot_bound(bound, out / "bound.png")
    tick("error bound")
    drag = drag_experiment(model, n=b["n"], seed=seed, sampling=reverse, drag_model=drag_model)
    plot_drag(drag, out)
    for key in ("alone", "product_drag"):
        drag[key] = {k: v for k, v in drag[key].items() if not k.startswith("_")}
    tick("drag")
    report = {"budget": budget, "stc": stc, "stc_stress": stress, "stc_warm_start": warm, "stc_warm_start_stress": warm_stress, "bound": bound, "drag": drag,
              "targets": targets(stc, warm), "wall_s": time.perf_counter() - t0,
              "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "compose.json").write_text(dumps(report, indent=2) + "\n")
    return report


def targets(stc: dict[str, Any], warm: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets, each with the measured value and whether it is met."""
    rows = stc["rows"]
    dyn = max(rows[k]["dynamics_ratio_to_alone"] or math.inf for k in ("product", "negation", "product_mcmc"))
    paired = warm["paired_iterations_median"]
    composed_iters = min((v for k, v in paired.items() if k not in ("cold", "uncomposed") and v is not None),
                         default=None)
    return {
        "product_mcmc_violation_le_1pct": {"value": rows["product_mcmc"]["violation_percent"],
                                           "met": rows["product_mcmc"]["violation_percent"] <= 1.0},
        "negation_violation_le_0.6pct": {"value": rows["negation"]["violation_percent"],
                                         "met": rows["negation"]["violation_percent"] <= 0.6},
        "dynamics_ratio_le_1.2": {"value": dyn, "met": dyn <= 1.2},
        "composed_fewer_iterations": {"value": {"composed": composed_iters, "uncomposed": paired.get("uncomposed")},
                                      "met": bool(composed_iters is not None and paired.get("uncomposed") is not None
                                                  and composed_iters < paired["uncomposed"])},
    }
