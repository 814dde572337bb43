"""`evaluate samples`: TrajDiffuser's samples against the optimizer on held-out problems.

For each of the first `n_problems` converged problems of a held-out store (by index), draw
`samples_per_problem` conditioned samples and measure, in physical units:
  * the dynamics violation per state group (metrics.py), and the same for the straight-line
    guess of that problem (the issue's yardstick: ratio <= 0.25 per group);
  * the relative error of the median sampled t_f against the optimizer's t_f;
  * quaternion-norm error and mass-increase violations.
Writes evaluation.json, dynamics_violation.png (the paper's figure: mean and std per variable
per node) and comparison.png (diffusion vs optimizer panels) to `out_dir`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..jsonio import dumps
from ..layout import ROW_NAMES, Trajectory
from ..threads import limited
from .metrics import (STATE_GROUPS, group_violations, mass_increase, node_defects, quaternion_norm_error,
                      straight_line_guess)

# the targets of the issue "generative model" for the energy model's own samples
VIOLATION_RATIO_TARGET = 0.25  # every state group's defect <= 0.25x the straight line's
T_F_TARGET = 0.05  # median t_f within 5 % of the optimizer's
FIRST_INTERVAL_TARGET = 2.0  # the first interval's defect <= 2x the mean of the others


@limited()
def evaluate_samples(model, data: str | Path, out_dir: str | Path, n_problems: int = 20,
                     samples_per_problem: int = 10, steps: int | None = None, sampler: str | None = None,
                     seed: int = 0, progress=None, compose: dict | None = None, sampling=None,
                     project: int = 0, guidance: float | None = None,
                     spacing: float | None = None, guidance_below: int | None = None) -> dict[str, Any]:
    """`compose` / `sampling`: draw composed samples instead (compose.draw), e.g. with the
    dynamics energy `product:dynamics`; `project`: Gauss-Newton steps of each sample onto the
    dynamics after sampling (projection.py)."""
    from ..compose import describe, draw
    from ..dataset import TrajectoryStore

    store = TrajectoryStore.open(data)
    rec = store.read("converged", fields=["index", "z", "t_f"])
    problems = store.problems("converged")[:n_problems]
    if not problems:
        raise ValueError(f"{data}: no converged problems to evaluate on")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    sample_defects, guess_defects, tf_errors, quat_err, mass_viol, walls = [], [], [], [], [], []
    shown, references, spreads = [], [], []
    for i, problem in enumerate(problems):
        result = draw(model, problem, samples_per_problem, seed=seed + i, steps=steps, sampler=sampler,
                      compose=compose, sampling=sampling, project=project, guidance=guidance,
                      spacing=spacing, guidance_below=guidance_below)
        walls.append(result.wall_s)
        sample_defects.append(np.stack([node_defects(z, t, problem) for z, t in zip(result.z, result.t_f)]))
        guess = straight_line_guess(problem)
        guess_defects.append(node_defects(guess.z, guess.t_f, problem))
        t_opt = float(rec["t_f"][i])
        tf_errors.append(abs(float(np.median(result.t_f)) - t_opt) / t_opt)
        quat_err.append(quaternion_norm_error(result.z))
        mass_viol.append(mass_increase(result.z))
        spreads.append(float(model.scaler.encode(result.z, result.t_f).std(dim=0).mean()) if len(result.z) > 1 else 0.0)
        shown.append(Trajectory(result.z[0], float(result.t_f[0])) if result.t_f[0] > 0 else None)
        references.append(Trajectory(rec["z"][i], t_opt))
        if progress:
            progress(i + 1, len(problems))

    D = np.concatenate(sample_defects)  # (P*S, K-1, 14)
    G = np.stack(guess_defects)  # (P, K-1, 14)
    sample_groups, guess_groups = group_violations(D), group_violations(G)
    groups = {}
    for g in STATE_GROUPS:  # samples with t_f <= 0 cannot be propagated: counted as invalid below
        s_mean, g_mean = _nanmean(sample_groups[g]), _nanmean(guess_groups[g])
        ratio = s_mean / g_mean if s_mean is not None and g_mean else None
        groups[g] = {"diffusion_mean": s_mean, "straight_line_mean": g_mean, "ratio": ratio,
                     "meets_target": bool(ratio is not None and ratio <= VIOLATION_RATIO_TARGET)}
    tf_errors_a = np.asarray(tf_errors)
    quat = np.concatenate(quat_err)
    optima = model.scaler.encode(np.stack([r.z for r in references]), np.array([r.t_f for r in references]))
    report = {
        "data": str(data), "n_problems": len(problems), "samples_per_problem": samples_per_problem,
        "sampler": result.sampler, "steps": result.steps, "seed": seed, "guidance": result.guidance,
        "spacing": result.spacing, "guidance_below": result.guidance_below,
        "compose": describe(compose) if compose else None, "project_iterations": project,
        "sampling": sampling.to_dict(model) if sampling is not None else None,
        "model": {k: model.meta.get(k) for k in ("net", "dataset", "train")},
        "dynamics_violation": groups,
        "dynamics_target_met": all(v["meets_target"] for v in groups.values()),
        "t_f_relative_error": {"median": float(np.median(tf_errors_a)), "mean": float(np.mean(tf_errors_a)),
                               "target": T_F_TARGET,
                               "fraction_within_target": float(np.mean(tf_errors_a <= T_F_TARGET))},
        "t_f_target_met": bool(np.median(tf_errors_a) <= T_F_TARGET),
        "first_interval": first_interval_ratio(sample_defects, G),
        "last_interval": last_interval_summary(sample_groups, guess_groups),
        # per-entry std in the model's scaled units: of one problem's draws (mean over problems)
        # and of the optima across the problems; conditioning should make the first far smaller
        "spread": {"draws_per_problem": float(np.mean(spreads)),
                   "optima_across_problems": float(optima.std(dim=0).mean()) if len(references) > 1 else None},
        "invalid_t_f_fraction": float(np.mean(~np.isfinite(D[:, 0, 0]))),
        "quaternion_norm_error": {"mean": float(quat.mean()), "max": float(quat.max())},
        "mass_increase_fraction": float(np.mean(np.concatenate(mass_viol) > 0)),
        "sample_wall_s_per_problem": {"median": float(np.median(walls)), "max": float(np.max(walls))},
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    plot_violation(D, G, out_dir / "dynamics_violation.png")
    from ..plotting import plot_trajectories

    pairs = [(s, r) for s, r in zip(shown, references) if s is not None]
    plot_trajectories([s for s, _ in pairs], out_dir / "comparison.png", title="TrajDiffuser vs optimizer",
                      references=[r for _, r in pairs], label="diffusion samples")
    (out_dir / "evaluation.json").write_text(dumps(report, indent=2) + "\n")
    report["files"] = [str(out_dir / f) for f in ("evaluation.json", "dynamics_violation.png", "comparison.png")]
    return report


def first_interval_ratio(sample_defects: list[np.ndarray], guess_defects: np.ndarray) -> dict[str, float | None]:
    """How much more the first interval (from the inpainted initial state to node 1) violates
    the dynamics than the others: per problem, |d_k| averaged over samples and over each state
    group's rows in units of the straight line's mean for that group, then interval 0 over
    the mean of intervals 1..K-2; the median (and max) over problems, against FIRST_INTERVAL_TARGET."""
    from ..layout import GROUPS

    scale = np.ones(guess_defects.shape[-1])
    for g in STATE_GROUPS:
        scale[GROUPS[g]] = max(float(np.nanmean(np.abs(guess_defects[..., GROUPS[g]]))), 1e-12)
    ratios = []
    for D in sample_defects:  # (S, K-1, 14) of one problem
        valid = D[np.isfinite(D[:, 0, 0])]
        if not len(valid):
            continue
        per_interval = (np.abs(valid) / scale).mean(axis=(0, 2))
        ratios.append(per_interval[0] / max(per_interval[1:].mean(), 1e-12))
    median = float(np.median(ratios)) if ratios else None
    return {"median": median, "max": float(np.max(ratios)) if ratios else None, "target": FIRST_INTERVAL_TARGET,
            "meets_target": bool(median is not None and median <= FIRST_INTERVAL_TARGET)}


def last_interval_summary(sample_groups: dict[str, np.ndarray], guess_groups: dict[str, np.ndarray]) -> dict:
    """The last interval (node K-2 to the final conditions) per state group: the samples' mean
    defect there in physical units, in units of the straight line's mean per interval, and
    over the samples' own mean on the other intervals. A model that simulates its states
    from the thrust (representation.py) has all its defect here: what its simulation misses
    of the final conditions, so it is reported beside the mean over intervals."""
    out = {}
    for g in STATE_GROUPS:
        last, others = _nanmean(sample_groups[g][:, -1]), _nanmean(sample_groups[g][:, :-1])
        line = _nanmean(guess_groups[g])
        out[g] = {"mean": last, "vs_straight_line_mean": last / line if last is not None and line else None,
                  "vs_other_intervals": last / others if last is not None and others else None}
    return out


def _nanmean(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


def plot_violation(D: np.ndarray, G: np.ndarray, path: Path) -> Path:
    """Mean and std of |d_k| per state variable per node (samples), with the straight-line
    guess's mean dashed: the paper's dynamics-violation figure."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(18, 9), dpi=100, layout="constrained")
    nodes = np.arange(1, D.shape[1] + 1)
    A, B = np.abs(D[np.isfinite(D[:, 0, 0])]), np.abs(G)  # valid samples only
    if len(A) == 0:
        A = np.zeros((1, *D.shape[1:]))
    for j in range(14):
        ax = fig.add_subplot(3, 5, j + 1)
        mean, std = A[:, :, j].mean(axis=0), A[:, :, j].std(axis=0)
        ax.plot(nodes, mean, color="tab:blue", label="diffusion, mean")
        ax.fill_between(nodes, np.maximum(mean - std, 0), mean + std, color="tab:blue", alpha=0.25, label="± std")
        ax.plot(nodes, np.nanmean(B[:, :, j], axis=0), color="k", ls="--", lw=1, label="straight line")
        ax.set_title(f"|{ROW_NAMES[j]}| violation", fontsize=10)
        ax.set_xlabel("node k+1", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(True, alpha=0.3)
        if j == 0:
            ax.legend(fontsize=8)
    fig.suptitle(f"Dynamics violation |x_k+1 - F(x_k, u)| per variable, {len(A)} valid samples (physical units)")
    fig.savefig(path, format="png")
    return path
