"""`trajdiffuser report`: every figure and table of the guidance issue in one HTML page.

Budgets: `small` (minutes; exercised by CI) and `full` (the published one). Everything is
recomputed from the code and the shipped model (or --model); the page records the command,
machine, date and the model's training data beside each number, and the paper's numbers
next to ours.
"""

from __future__ import annotations

import base64
import html
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..jsonio import dumps

BUDGETS = {
    # held-out problems (seed 2) for sample quality, warm-start and optimality experiments
    "small": {"heldout_n": 12, "solve_n": 6, "warm_n": 6, "eval_problems": 4, "eval_samples": 4, "mse_n": 8,
              "runtime_counts": (1, 10), "ddpm": False},
    "full": {"heldout_n": 200, "solve_n": 50, "warm_n": 50, "eval_problems": 20, "eval_samples": 10, "mse_n": 50,
             "runtime_counts": (1, 10, 50, 100), "ddpm": True},
}
HELDOUT_SEED = 2
# Gauss-Newton steps of the "projected onto the dynamics" variants (projection.py)
EVAL_PROJECT = 6


@dataclass
class Section:
    title: str
    html: str


def make_report(out_dir: str | Path, budget: str = "small", model=None, progress=None) -> dict[str, Any]:
    from ..bench import bench_solve, bench_warmstart, machine_info
    from ..dataset import GenerateConfig, generate
    from ..diffusion import TrajDiffuser
    from .paper import degree_of_optimality, plot_runtime, runtime
    from .compose import evaluate_compose
    from .samples import evaluate_samples

    if budget not in BUDGETS:
        raise ValueError(f"budget '{budget}' is not known (allowed: {', '.join(BUDGETS)})")
    b = BUDGETS[budget]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model or TrajDiffuser.load()
    step = _stepper(progress, 7)
    t0 = time.perf_counter()
    results: dict[str, Any] = {"budget": budget, "version": __version__, "machine": machine_info(),
                               "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "model": {k: model.meta.get(k) for k in ("net", "dataset", "train")}}
    heldout = out / f"heldout-seed{HELDOUT_SEED}"
    generate(GenerateConfig(n=b["heldout_n"], seed=HELDOUT_SEED, out=heldout, workers=2))
    step("held-out problems")
    results["solve"] = bench_solve(n=b["solve_n"], seed=HELDOUT_SEED)
    results["solve"].pop("rows", None)
    step("cold solves")
    results["warmstart"] = bench_warmstart(n=b["warm_n"], seed=HELDOUT_SEED, model=model)
    results["warmstart"].pop("rows", None)
    step("warm starts")
    quality = dict(n_problems=b["eval_problems"], samples_per_problem=b["eval_samples"])
    results["samples"] = evaluate_samples(model, heldout, out / "samples", **quality)
    results["sample_variants"] = {f"ddim, projected ({EVAL_PROJECT} Gauss-Newton steps)": evaluate_samples(
        model, heldout, out / "samples-projected", project=EVAL_PROJECT, **quality)}
    if model.student is not None:
        results["sample_variants"]["distilled (one pass)"] = evaluate_samples(
            model, heldout, out / "samples-distilled", sampler="distilled", **quality)
    step("sample quality")
    results["optimality"] = {"paper": degree_of_optimality(model, n=b["mse_n"]),
                             "paper_vehicle": degree_of_optimality(model, n=b["mse_n"], vehicle=True),
                             "conditional": degree_of_optimality(model, n=b["mse_n"], conditional_seed=HELDOUT_SEED),
                             "conditional_projected": degree_of_optimality(
                                 model, n=b["mse_n"], conditional_seed=HELDOUT_SEED, project=EVAL_PROJECT)}
    if model.student is not None:  # land's sampler
        results["optimality"]["paper_distilled"] = degree_of_optimality(model, n=b["mse_n"], sampler="distilled")
        results["optimality"]["conditional_distilled"] = degree_of_optimality(
            model, n=b["mse_n"], conditional_seed=HELDOUT_SEED, sampler="distilled")
    step("degree of optimality")
    results["runtime"] = runtime(model, counts=b["runtime_counts"], include_ddpm=b["ddpm"])
    plot_runtime(results["runtime"], out / "runtime.png")
    step("runtime")
    results["compose"] = evaluate_compose(model, out / "compose", budget=budget, data=heldout)
    step("composition (C-TrajDiffuser)")
    results["wall_s"] = time.perf_counter() - t0
    (out / "report.json").write_text(dumps(results, indent=2) + "\n")
    (out / "report.html").write_text(render_html(results, out))
    return results


def _stepper(progress, total: int):
    state = {"done": 0}

    def step(label: str) -> None:
        state["done"] += 1
        if progress:
            progress(state["done"], total, label)
    return step


# ---------------------------------------------------------------------------------------
# HTML
# ---------------------------------------------------------------------------------------

def render_html(r: dict[str, Any], out: Path) -> str:
    sections = [_overview(r), _warm_section(r), _quality_section(r, out), _optimality_section(r),
                _runtime_section(r, out)]
    if "compose" in r:
        sections.append(_compose_section(r, out))
    body = "\n".join(f"<section><h2>{html.escape(s.title)}</h2>\n{s.html}</section>" for s in sections)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>TrajDiffuser report ({r['budget']})</title>
<style>body{{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}}
table{{border-collapse:collapse;margin:0.5em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
th{{background:#eee}}td:first-child,th:first-child{{text-align:left}}img{{max-width:100%}}
.met{{color:#1a7f37;font-weight:600}}.missed{{color:#b42318;font-weight:600}}code{{background:#f4f4f4}}</style>
</head><body><h1>TrajDiffuser: warm-started 6-DoF powered-descent guidance</h1>
<p>Budget <code>{r['budget']}</code>; generated by <code>trajdiffuser report --budget {r['budget']}</code>
(version {html.escape(str(r['version']))}) on {html.escape(_machine(r))}, {r['date']}, in {r['wall_s']:.0f} s.
Held-out problems: seed {HELDOUT_SEED} (the model was trained on seed
{html.escape(str((r['model'].get('dataset') or {}).get('root_seed')))}).</p>
{body}</body></html>
"""


def _machine(r: dict[str, Any]) -> str:
    m = r["machine"]
    return f"{m['cpus']}-CPU {m['machine']} machine, Python {m['python']}"


def _table(header: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_cell(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return '<span class="met">met</span>' if value else '<span class="missed">missed</span>'
    if isinstance(value, float):
        return f"{value:.4g}"
    return html.escape("-" if value is None else str(value))


def _img(out: Path, rel: str) -> str:
    path = out / rel
    if not path.is_file():
        return ""
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<p><img alt="{html.escape(rel)}" src="data:image/png;base64,{data}"></p>'


def _overview(r: dict[str, Any]) -> Section:
    s = r["solve"]
    rows = [["converged (T/W >= 1.05)", s.get("converged_rate_tw_ge_1_05"), "", ""],
            ["... excluding those proven infeasible", s.get("converged_rate_tw_ge_1_05_excluding_proven_infeasible"),
             "", ""],
            ["median iterations", s["iterations_converged"]["median"], "", ""],
            ["median wall per converged solve [s]", s["wall_s_converged"]["median"], 4.2, ""]]
    return Section("Optimizer alone (cold starts, held-out problems)",
                   _table(["metric", "this project", "paper", ""], rows))


def _warm_section(r: dict[str, Any]) -> Section:
    w = r["warmstart"]
    c, h = w["cold"], w["warm"]
    ratios = w.get("ratios") or {}
    rows = [["converged rate (T/W >= 1)", c["converged_rate"], h["converged_rate"], "warm >= cold",
             (h["converged_rate"] or 0) >= (c["converged_rate"] or 0)],
            ["median iterations", c["iterations_median"], h["iterations_median"], "warm <= 0.5x cold",
             bool(ratios and ratios["iterations"] <= 0.5)],
            ["median wall [s] (sampling included)", c["wall_median_s"], h["wall_median_s"], "warm <= 0.7x cold",
             bool(ratios and ratios["wall"] <= 0.7)],
            ["land end to end, median [s]", None, h["wall_median_s"], "<= 0.3 s",
             bool(h["wall_median_s"] is not None and h["wall_median_s"] <= 0.3)],
            ["fallbacks to cold start", None, h.get("fallbacks"), "", None]]
    if "wall_paired_median" in ratios:
        rows.insert(3, ["warm / cold wall per problem, median", None, ratios["wall_paired_median"], "(reported)", None])
    extra = ""
    if "t_f_warm_vs_cold" in w:
        t = w["t_f_warm_vs_cold"]
        extra = (f"<p>t_f of warm vs cold solutions of the same problem: median relative difference "
                 f"{t['median_relative']:+.2%}, warm lower in {t['fraction_warm_lower']:.0%} of {t['n']}.</p>")
    return Section(f"Does the warm start pay? ({w['n']} held-out problems, {w['samples']} samples each)",
                   _table(["metric", "cold", "warm (land)", "target", ""], rows) + extra)


def _quality_section(r: dict[str, Any], out: Path) -> Section:
    q = r["samples"]
    rows = [[g, v["diffusion_mean"], v["straight_line_mean"], v["ratio"], v["meets_target"]]
            for g, v in q["dynamics_violation"].items()]
    t = q["t_f_relative_error"]
    text = (f"<p>{q['n_problems']} held-out problems x {q['samples_per_problem']} samples; median relative t_f "
            f"error {t['median']:.2%} (target 10 %: {_cell(q['t_f_target_met'])}); quaternion-norm error mean "
            f"{q['quaternion_norm_error']['mean']:.3g}; samples with a mass increase "
            f"{q['mass_increase_fraction']:.0%}.</p>")
    variants = [["ddim (the model alone)", *(v["ratio"] for v in q["dynamics_violation"].values()), t["median"]]]
    for name, v in r.get("sample_variants", {}).items():
        variants.append([name, *(g["ratio"] for g in v["dynamics_violation"].values()),
                         v["t_f_relative_error"]["median"]])
    groups = list(q["dynamics_violation"])
    return Section("Sample quality (physical units)",
                   _table(["state group", "diffusion mean violation", "straight-line guess", "ratio",
                           "ratio <= 0.25"], rows) + text
                   + "<p>Violation ratio (sample / straight-line guess) per state group, by sampling:</p>"
                   + _table(["sampling", *groups, "median t_f error"], variants)
                   + _img(out, "samples/dynamics_violation.png") + _img(out, "samples/comparison.png"))


OPTIMALITY_COLUMNS = {"paper": "paper protocol (unconditional)",
                      "paper_vehicle": "paper protocol, samples conditioned on the widest-bound vehicle",
                      "conditional": "conditional (held-out problems)",
                      "conditional_projected": f"conditional, projected ({EVAL_PROJECT} steps)",
                      "paper_distilled": "paper protocol, each trajectory redrawn by the distilled sampler "
                                         "for the problem its DDIM sample poses",
                      "conditional_distilled": "conditional, distilled sampler (land's)"}


def _optimality_section(r: dict[str, Any]) -> Section:
    """One MSE column per protocol measured, '*' where a value is not below the paper's."""
    runs = {key: r["optimality"][key] for key in OPTIMALITY_COLUMNS if key in r["optimality"]}
    names = list(next(iter(runs.values()))["table"])

    def cell(run: dict, name: str) -> str:
        row = run["table"][name]
        return "-" if row["mse"] is None else f"{row['mse']:.4g}" + ("" if row["below_paper"] else " *")

    rows = [[name, runs[next(iter(runs))]["table"][name]["paper_mse"], *(cell(run, name) for run in runs.values())]
            for name in names]
    rows.append(["all below the paper's", "", *("yes" if run["all_below_paper"] else "no" for run in runs.values())])
    text = "".join(f"<p>{html.escape(OPTIMALITY_COLUMNS[key])}: {run['n_converged']} of {run['n_samples']} "
                   f"samples re-converged ({html.escape(str(run['statuses']))}).</p>" for key, run in runs.items())
    return Section("Degree of optimality (paper Table MSE): sample vs the optimum warm-started from it",
                   _table(["variable", "paper MSE", *(OPTIMALITY_COLUMNS[k] for k in runs)], rows)
                   + "<p>* not below the paper's value.</p>" + text)


def _runtime_section(r: dict[str, Any], out: Path) -> Section:
    rows = [[x["n"], x["diffusion_ddim_s"], x.get("diffusion_ddpm_s"), x["optimizer_sequential_s"],
             x["optimizer_pool_s"], x["paper_diffusion_s"], x["paper_optimizer_s"]] for x in r["runtime"]["rows"]]
    return Section("Runtime (paper Figure samplingruntime) [s]",
                   _table(["trajectories", "diffusion DDIM", "diffusion DDPM", "SCvx sequential",
                           f"SCvx {r['runtime']['workers']} processes", "paper diffusion", "paper optimizer"], rows)
                   + _img(out, "runtime.png"))


def _compose_section(r: dict[str, Any], out: Path) -> Section:
    c = r["compose"]
    parts = []
    for key, title in (("stc", "paper trigger speed"), ("stc_stress", "lower trigger speed")):
        s = c[key]
        rows = [[name, row["violation_percent"], row.get("paper_percent"), row["dynamics_violation"]["mean"],
                 row["dynamics_ratio_to_alone"], row.get("mean_accept"), row["wall_s"]] for name, row in s["rows"].items()]
        parts.append(f"<h3>STC violation, V_alpha = {s['V_alpha']:g} ({title}), {s['n']} unconditional samples, "
                     f"seed {s['seed']}</h3>" + _table(["set", "nodes violated [%]", "paper [%]", "dynamics violation",
                                                        "x alone", "MALA accept", "wall [s]"], rows))
    for key in ("stc_warm_start", "stc_warm_start_stress"):
        w = c[key]
        rows = [[kind, f"{v['converged']}/{v['n']}", v["iterations_median"], w["paired_iterations_median"].get(kind),
                 v["wall_median_s"]] for kind, v in w["summary"].items()]
        parts.append(f"<h3>SCvx with the STC enabled, V_alpha = {w['V_alpha']:g} ({w['n_problems']} held-out "
                     f"problems, seed {w['seed']}; STC triggered at {_cell(w['triggered_fraction'])} of the cold "
                     f"solutions' nodes)</h3>"
                     + _table(["start", "converged", "median iterations",
                               f"paired median ({w['n_paired']} all converged)", "median wall [s]"], rows))
    b = c["bound"]
    parts.append("<h3>Composition error bound (Eq. bound)</h3>"
                 + _table(["T", f"bound (d = {b['d']})", "bound (paper's d = 2)"],
                          [[row["T"], row["bound"], row["bound_paper_d2"]] for row in b["rows"]]))
    d = c["drag"]
    rows = [[k, d["alone"]["metrics"][k], d["product_drag"]["metrics"][k], v] for k, v in d["relative_change"].items()]
    parts.append("<h3>Product with the 3-DoF drag model</h3>"
                 + _table(["metric (mean over samples)", "TrajDiffuser", "x drag", "relative change"], rows))
    parts.append("<h3>Targets</h3>" + _table(["target", "measured", ""],
                                             [[k, str(v["value"]), v["met"]] for k, v in c["targets"].items()]))
    figures = "".join(_img(out, f"compose/{name}") for name in
                      ("stc_violation.png", "stc_violation_stress.png", "bound.png", "drag_positions.png",
                       "drag_velocity.png"))
    return Section("C-TrajDiffuser: composition at sampling time", "".join(parts) + figures)
