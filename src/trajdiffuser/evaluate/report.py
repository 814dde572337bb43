"""`trajdiffuser report`: every figure and table of the guidance issue in one HTML page.

Budgets: `small` (minutes; exercised by CI) and `full` (the published one). Everything is
recomputed from the code and the shipped model (or --model); the page records the command,
machine, date and the model's training data beside each number, and the paper's numbers
next to ours. Figures and tables are numbered, with captions; the paper's figures, tables
and equations are cited by the numbers the compiled paper shows (PAPER_NUMBERS). Each figure
is written as PNG (embedded in the page) and SVG beside it.
"""

from __future__ import annotations

import base64
import html
import math
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..jsonio import dumps
from ..threads import limited

BUDGETS = {
    # held-out problems (seed 2) for sample quality, warm-start and optimality experiments;
    # runtime_repeats: each runtime point is measured that many times (interleaved), the page
    # shows the median and the min-max range
    "small": {"heldout_n": 12, "solve_n": 6, "warm_n": 6, "eval_problems": 4, "eval_samples": 4, "mse_n": 8,
              "runtime_counts": (1, 10), "runtime_repeats": 3, "ddpm": False},
    "full": {"heldout_n": 200, "solve_n": 50, "warm_n": 50, "eval_problems": 20, "eval_samples": 10, "mse_n": 50,
             "runtime_counts": (1, 10, 50, 100), "runtime_repeats": 3, "ddpm": True},
}
HELDOUT_SEED = 2
# Gauss-Newton steps of the "projected onto the dynamics" variants (projection.py)
EVAL_PROJECT = 6
# the landing figure: the first of these held-out problems (seed 2) that `land` solves
LANDING_CANDIDATES = 5

# The numbers the compiled paper (/work/shared/paper, class IEEEAerospaceCLS) shows for the
# LaTeX labels this page cites: figure (figure and figure*, one counter), table and equation
# environments counted in source order, comments skipped, each numbered align line counted
# (lines with \nonumber not); the class numbers all three in Arabic ("Figure 10", "Table 4").
PAPER_NUMBERS = {
    "fig:generated_trajectories_position": "Figure 3",
    "fig:mass_over_time": "Figure 4",
    "fig:thrust_components_over_time": "Figure 8",
    "fig:constraint_violation": "Figure 9",
    "fig:samplingruntime": "Figure 10",
    "fig:generated_trajectories_position_statetriggered": "Figure 11",
    "fig:generated_trajectories_prodcomp_statetriggered": "Figure 12",
    "fig:generated_trajectories_prodcomp_statetriggeredneg": "Figure 13",
    "fig:drag": "Figure 14",
    "fig:dragvel": "Figure 15",
    "fig:boundplot": "Figure 16",
    "tab: MSE": "Table 4",
    "eq: bound": "Eq. (24)",  # the variance form of the bound, the second line of a two-line align
}


def _paper(label: str) -> str:
    """'the paper's Figure 10' for a LaTeX label."""
    return f"the paper's {PAPER_NUMBERS[label]}"


@dataclass
class Section:
    title: str
    html: str
    anchor: str = ""  # the section's id in the page (default: from the title)


@limited()  # the thread policy for library callers too (the CLI sets it for the process)
def make_report(out_dir: str | Path, budget: str = "small", model=None, progress=None) -> dict[str, Any]:
    from ..bench import bench_solve, bench_warmstart, machine_info
    from ..dataset import GenerateConfig, generate
    from ..diffusion import TrajDiffuser
    from .paper import degree_of_optimality
    from .compose import evaluate_compose
    from .samples import evaluate_samples

    if budget not in BUDGETS:
        raise ValueError(f"budget '{budget}' is not known (allowed: {', '.join(BUDGETS)})")
    b = BUDGETS[budget]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model or TrajDiffuser.load()
    step = _stepper(progress, 8)
    t0 = time.perf_counter()
    results: dict[str, Any] = {"budget": budget, "version": __version__, "machine": machine_info(),
                               "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "model": {k: model.meta.get(k) for k in ("net", "dataset", "train")}}
    with svg_copies():
        heldout = out / f"heldout-seed{HELDOUT_SEED}"
        generate(GenerateConfig(n=b["heldout_n"], seed=HELDOUT_SEED, out=heldout, workers=2))
        step("held-out problems")
        results["solve"] = bench_solve(n=b["solve_n"], seed=HELDOUT_SEED)
        results["solve"].pop("rows", None)
        step("cold solves")
        results["warmstart"] = bench_warmstart(n=b["warm_n"], seed=HELDOUT_SEED, model=model)
        results["warmstart"].pop("rows", None)
        step("warm starts")
        results["landing"] = landing(model, out)
        step("landing figure")
        quality = dict(n_problems=b["eval_problems"], samples_per_problem=b["eval_samples"])
        results["samples"] = evaluate_samples(model, heldout, out / "samples", **quality)
        with svg_copies(enabled=False):  # the variants' figures are not on the page
            results["sample_variants"] = {f"ddim, projected ({EVAL_PROJECT} Gauss-Newton steps)": evaluate_samples(
                model, heldout, out / "samples-projected", project=EVAL_PROJECT, **quality)}
            if model.student is not None:
                results["sample_variants"]["distilled (one pass)"] = evaluate_samples(
                    model, heldout, out / "samples-distilled", sampler="distilled", **quality)
        step("sample quality")
        results["optimality"] = {"paper": degree_of_optimality(model, n=b["mse_n"]),
                                 "paper_vehicle": degree_of_optimality(model, n=b["mse_n"], vehicle=True),
                                 "paper_data": degree_of_optimality(None, n=b["mse_n"], data=True),
                                 "conditional": degree_of_optimality(model, n=b["mse_n"], conditional_seed=HELDOUT_SEED),
                                 "conditional_projected": degree_of_optimality(
                                     model, n=b["mse_n"], conditional_seed=HELDOUT_SEED, project=EVAL_PROJECT)}
        if model.student is not None:  # land's sampler
            results["optimality"]["paper_distilled"] = degree_of_optimality(model, n=b["mse_n"], sampler="distilled")
            results["optimality"]["conditional_distilled"] = degree_of_optimality(
                model, n=b["mse_n"], conditional_seed=HELDOUT_SEED, sampler="distilled")
        step("degree of optimality")
        results["runtime"] = runtime_repeated(model, b["runtime_counts"], b["ddpm"], b["runtime_repeats"])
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


@contextmanager
def svg_copies(enabled: bool = True):
    """While the report runs, every figure saved as DIR/name.png is also saved as DIR/name.svg.

    The figures are drawn by several modules (samples, compose, plotting, this one), each of
    which writes a PNG; this wraps matplotlib's Figure.savefig for the duration of the block
    (and restores it after) rather than giving each of them an SVG option. enabled=False
    inside such a block: PNG only (figures the page does not show)."""
    from matplotlib.figure import Figure

    before = Figure.savefig
    original = getattr(before, "_png_only", before)

    def savefig(self, fname, *args, **kwargs):
        result = original(self, fname, *args, **kwargs)
        if isinstance(fname, (str, Path)) and str(fname).lower().endswith(".png"):
            kwargs = {k: v for k, v in kwargs.items() if k not in ("format", "dpi", "metadata")}
            original(self, Path(fname).with_suffix(".svg"), *args, format="svg", **kwargs)
        return result

    savefig._png_only = original
    Figure.savefig = savefig if enabled else original
    try:
        yield
    finally:
        Figure.savefig = before


# ---------------------------------------------------------------------------------------
# the experiments this module adds: the landing figure, repeated runtime
# ---------------------------------------------------------------------------------------

def landing(model, out: Path, seed: int = HELDOUT_SEED, candidates: int = LANDING_CANDIDATES) -> dict[str, Any]:
    """`land` (warm start, with a cold solve of the same problem for comparison) on the first
    of held-out problems 0..candidates-1 it solves; its trajectory figure (plotting.plot_trajectory)
    as DIR/landing_warm.png, the cold solution's as DIR/landing_cold.png."""
    from ..guidance import land
    from ..plotting import plot_trajectory
    from ..problem import sample_problem

    for index in range(candidates):
        problem = sample_problem(seed, index)
        if problem.infeasibility_reason() is not None:
            continue
        result = land(problem, model, compare=True)
        if result.converged:
            break
    else:
        return {"seed": seed, "index": None, "candidates": candidates}
    s = result.summary()
    how = s["sampling"]
    sampler = how.get("sampler") or "?"
    drawn = f"{how.get('samples')} {sampler} samples" + (f" of {how['steps']} steps" if how.get("steps")
                                                          and sampler != "distilled" else "")
    start = "cold start (fallback)" if result.fallback else f"warm start from the best-ranked of {drawn}"
    plot_trajectory(result.result.trajectory, out / "landing_warm.png", problem,
                    title=f"land on held-out problem {index} (seed {seed}): {start}; "
                          f"{s['iterations']} SCvx iterations, {result.wall_s:.3g} s with sampling")
    figures = ["landing_warm.png"]
    cold = result.cold
    if cold is not None and cold.converged:
        plot_trajectory(cold.trajectory, out / "landing_cold.png", problem,
                        title=f"the same problem, cold start (the optimizer alone): "
                              f"{cold.iterations} SCvx iterations, {cold.wall_s:.3g} s")
        figures.append("landing_cold.png")
    return {"seed": seed, "index": index, "problem": problem.to_dict(),
            "thrust_to_weight": problem.thrust_to_weight, "figures": figures, **s}


RUNTIME_SERIES = ("diffusion_ddim_s", "diffusion_ddpm_s", "optimizer_sequential_s", "optimizer_pool_s")


def runtime_repeated(model, counts: tuple[int, ...], include_ddpm: bool, repeats: int) -> dict[str, Any]:
    """paper.runtime `repeats` times (the repeats interleaved, so a drift of the machine's speed
    spreads over all points): each measured series holds the median, and `<series>_repeats`
    every repeat's time."""
    from .paper import runtime

    runs = [runtime(model, counts=counts, include_ddpm=include_ddpm) for _ in range(max(1, repeats))]
    rows = []
    for i, first in enumerate(runs[0]["rows"]):
        row = dict(first)
        for key in RUNTIME_SERIES:
            values = [run["rows"][i].get(key) for run in runs]
            if any(v is None for v in values):
                continue
            row[key] = float(np.median(values))
            row[f"{key}_repeats"] = [float(v) for v in values]
        rows.append(row)
    return {**runs[0], "rows": rows, "repeats": len(runs)}


def plot_runtime(report: dict[str, Any], path: Path) -> Path:
    """Wall time vs number of trajectories (the paper's Figure 10), log-log: each measured point
    is the median of its repeats, with a bar from the fastest to the slowest and the repeats as
    dots; the paper's numbers dashed."""
    from matplotlib.figure import Figure

    rows = report["rows"]
    n = np.array([r["n"] for r in rows], dtype=float)
    repeats = report.get("repeats", 1)
    fig = Figure(figsize=(7.5, 4.8), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    measured = [("diffusion_ddim_s", "TrajDiffuser, DDIM (batched)", "tab:blue"),
                ("diffusion_ddpm_s", "TrajDiffuser, DDPM 1000 steps (batched)", "tab:cyan"),
                ("optimizer_sequential_s", "SCvx, sequential cold starts", "tab:red"),
                ("optimizer_pool_s", f"SCvx, {report['workers']}-process pool (start-up included)", "tab:orange")]
    shown = [m for m in measured if rows[0].get(m[0]) is not None]
    for j, (key, label, color) in enumerate(shown):
        x = n * 1.06 ** (j - (len(shown) - 1) / 2)  # side by side, so the bars do not overlap
        med = np.array([r[key] for r in rows])
        reps = [r.get(f"{key}_repeats", [r[key]]) for r in rows]
        lo, hi = med - np.array([min(v) for v in reps]), np.array([max(v) for v in reps]) - med
        ax.errorbar(x, med, yerr=[lo, hi], marker="o", ms=5, color=color, capsize=3, lw=1.5, label=label)
        for xi, v in zip(x, reps):
            ax.scatter([xi] * len(v), v, s=9, color=color, alpha=0.45, zorder=3)
    for key, label, color in (("paper_diffusion_s", "paper: diffusion", "tab:blue"),
                              ("paper_optimizer_s", "paper: optimizer", "tab:red")):
        points = [(r["n"], r[key]) for r in rows if r.get(key) is not None]
        if points:
            ax.plot(*zip(*points), marker="s", ms=4, mfc="none", color=color, ls="--", lw=1, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(n, [f"{int(v)}" for v in n])
    ax.set_xlabel("trajectories produced")
    ax.set_ylabel("wall time [s]")
    spread = f"median of {repeats} runs; bars: fastest to slowest; dots: each run" if repeats > 1 else "one run"
    ax.set_title(f"Time to produce n trajectories ({spread})", fontsize=9)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(path, format="png")
    return path


# ---------------------------------------------------------------------------------------
# HTML
# ---------------------------------------------------------------------------------------

class _H(str):
    """Text that is already HTML (not escaped again by _cell / _table)."""


def render_html(r: dict[str, Any], out: Path) -> str:
    sections = [_overview(r), _warm_section(r)]
    if r.get("landing"):
        sections.append(_landing_section(r, out))
    sections += [_quality_section(r, out), _optimality_section(r), _runtime_section(r, out)]
    if "compose" in r:
        sections.append(_compose_section(r, out))
    sections.append(_provenance_section(r))
    for s in sections:
        s.anchor = s.anchor or _slug(s.title)
    body = "\n".join(f'<section id="{s.anchor}"><h2>{html.escape(s.title)}</h2>\n{s.html}</section>' for s in sections)
    body, figures, tables = _numbered(body)
    toc = _contents(sections, figures, tables)
    dataset = r["model"].get("dataset") or {}
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>TrajDiffuser report ({html.escape(r['budget'])})</title>
<style>body{{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222;line-height:1.4}}
table{{border-collapse:collapse;margin:0.5em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
th{{background:#eee}}td:first-child,th:first-child{{text-align:left}}img{{max-width:100%}}
caption{{caption-side:top;text-align:left;padding:0.3em 0;max-width:1000px}}
figure{{margin:1.2em 0;border-top:1px solid #ddd;padding-top:0.5em}}figcaption{{font-size:0.95em;margin-top:0.3em}}
.files{{color:#666;font-size:0.9em}}nav ol{{margin:0.2em 0}}nav li{{margin:0.1em 0}}
.met{{color:#1a7f37;font-weight:600}}.missed{{color:#b42318;font-weight:600}}code{{background:#f4f4f4}}</style>
</head><body><h1>TrajDiffuser: warm-started 6-DoF powered-descent guidance</h1>
<p>Budget <code>{html.escape(r['budget'])}</code>; generated by <code>trajdiffuser report --budget {html.escape(r['budget'])}</code>
(version {html.escape(str(r['version']))}) on {html.escape(_machine(r))}, {html.escape(r['date'])}, in {_num(r['wall_s'])} s.
Held-out problems: seed {HELDOUT_SEED}; the model was trained on
{_count(dataset.get('n_train'))} trajectories of seed {html.escape(str(dataset.get('root_seed')))}.
All quantities are in the problem's non-dimensional units unless marked; "the paper" is the TrajDiffuser paper,
cited by its figure, table and equation numbers.</p>
{toc}
{body}</body></html>
"""


def _slug(title: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")[:48] or "section"


def _numbered(body: str) -> tuple[str, list[tuple[str, int, str]], list[tuple[str, int, str]]]:
    """Number the figures and tables in page order: each <figure id="fig-X" data-short=...> and
    <table id="tab-X" ...> gets the next number, and every ⟦fig-X⟧ / ⟦tab-X⟧ (captions and
    cross-references) becomes it. Returns the page and the (id, number, short title) lists."""
    numbers: dict[str, int] = {}
    found: dict[str, list[tuple[str, int, str]]] = {"fig": [], "tab": []}
    for kind, ident, short in re.findall(r'<(?:figure|table) id="(fig|tab)-([\w-]+)" data-short="([^"]*)"', body):
        number = len(found[kind]) + 1
        numbers[f"{kind}-{ident}"] = number
        found[kind].append((f"{kind}-{ident}", number, short))
    body = re.sub(r"⟦((?:fig|tab)-[\w-]+)⟧", lambda m: str(numbers.get(m[1], "?")), body)
    return body, found["fig"], found["tab"]


def _contents(sections: list[Section], figures: list, tables: list) -> str:
    items = []
    for s in sections:
        subs = re.findall(r'<h3 id="([\w-]+)">(.*?)</h3>', s.html)
        sub = "".join(f'<li><a href="#{a}">{t}</a></li>' for a, t in subs)
        items.append(f'<li><a href="#{s.anchor}">{html.escape(s.title)}</a>' + (f"<ol>{sub}</ol>" if sub else "")
                     + "</li>")
    figs = "".join(f'<li><a href="#{i}">Figure {n}</a>: {t}</li>' for i, n, t in figures)
    tabs = "".join(f'<li><a href="#{i}">Table {n}</a>: {t}</li>' for i, n, t in tables)
    return (f'<nav id="contents"><h2>Contents</h2><ol>{"".join(items)}</ol>'
            f'<details><summary>List of figures ({len(figures)})</summary><ul>{figs}</ul></details>'
            f'<details><summary>List of tables ({len(tables)})</summary><ul>{tabs}</ul></details></nav>')


def _machine(r: dict[str, Any]) -> str:
    m = r["machine"]
    return f"{m['cpus']}-CPU {m['machine']} machine, Python {m['python']}"


# --- numbers ---------------------------------------------------------------------------------

def _num(x: Any, sig: int = 3) -> str:
    """A number as HTML with `sig` significant digits: plain between 0.001 and 100000 (trailing
    zeros dropped), else m × 10^e; integers as they are; None and non-finite as '–'."""
    if x is None or isinstance(x, bool):
        return "–" if x is None else str(x)
    if isinstance(x, (int, np.integer)):
        return f"{int(x):d}".replace("-", "−")
    x = float(x)
    if not math.isfinite(x):
        return "–"
    if x == 0:
        return "0"
    e = math.floor(math.log10(abs(x)))
    if -3 <= e < 5:
        text = f"{x:.{max(sig - 1 - e, 0)}f}"
        if "." in text:
            text = text.rstrip("0").rstrip(".")
        return text.replace("-", "−")
    mantissa = round(x / 10 ** e, sig - 1)
    if abs(mantissa) >= 10:
        mantissa, e = mantissa / 10, e + 1
    m = f"{mantissa:.{sig - 1}f}".rstrip("0").rstrip(".").replace("-", "−")
    return f"{m} × 10<sup>{str(e).replace('-', '−')}</sup>"


def _pct(fraction: float | None, sig: int = 3) -> str:
    """A fraction as a percentage."""
    return "–" if fraction is None else f"{_num(100 * fraction, sig)} %"


def _sec(seconds: float | None) -> str:
    return "–" if seconds is None else f"{_num(seconds)} s"


def _count(n: Any) -> str:
    return "–" if n is None else f"{int(n):,}".replace(",", " ")


def _of(k: int | None, n: int | None) -> str:
    """'5 of 6 (83.3 %)'."""
    if not n or k is None:
        return "–"
    return f"{k} of {n} ({_pct(k / n)})"


def _ratio(x: float | None) -> str:
    return "–" if x is None else f"{_num(x)}×"


def _signed_pct(fraction: float | None) -> str:
    if fraction is None:
        return "–"
    return ("+" if fraction > 0 else "") + _pct(fraction)


STATUS_WORDS = {"converged": "converged", "max_iterations": "stopped at the iteration limit",
                "infeasible": "proven infeasible", "time_limit": "stopped at the time limit",
                "solver_error": "ended in a conic-solver error", "invalid_sample": "invalid samples (not solved)",
                "invalid_problem": "samples that pose no valid problem (not solved)"}


def _statuses(statuses: dict[str, int]) -> str:
    """{'converged': 7, 'max_iterations': 1} -> '7 converged, 1 stopped at the iteration limit'."""
    order = sorted(statuses.items(), key=lambda kv: (kv[0] != "converged", -kv[1]))
    return ", ".join(f"{n} {STATUS_WORDS.get(k, k.replace('_', ' '))}" for k, n in order) or "none"


# --- building blocks -------------------------------------------------------------------------

def _table(header: list[str], rows: list[list[Any]], caption: str | None = None, ident: str | None = None,
           short: str | None = None) -> str:
    """A table; with `ident` a numbered one (Table ⟦tab-ident⟧) whose `caption` is HTML."""
    head = "".join(f"<th>{h if isinstance(h, _H) else html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_cell(c)}</td>" for c in row) + "</tr>" for row in rows)
    if ident is None:
        return f"<table>{f'<caption>{caption}</caption>' if caption else ''}<tr>{head}</tr>{body}</table>"
    short = html.escape(short or re.sub(r"<[^>]+>", "", caption or ident)[:90], quote=True)
    return (f'<table id="tab-{ident}" data-short="{short}"><caption><b>Table ⟦tab-{ident}⟧.</b> {caption or ""}'
            f"</caption><tr>{head}</tr>{body}</table>")


def _cell(value: Any) -> str:
    if isinstance(value, _H):
        return value
    if isinstance(value, bool):
        return '<span class="met">met</span>' if value else '<span class="missed">missed</span>'
    if isinstance(value, (float, int, np.floating, np.integer)):
        return _num(value)
    return "–" if value is None else html.escape(str(value))


def _figure(out: Path, rel: str, ident: str, caption: str, short: str) -> str:
    """A numbered figure (Figure ⟦fig-ident⟧): the PNG embedded, links to the PNG and SVG files."""
    path = out / rel
    if not path.is_file():
        return ""
    data = base64.b64encode(path.read_bytes()).decode()
    links = [f'<a href="{html.escape(rel)}">PNG</a>']
    svg = Path(rel).with_suffix(".svg").as_posix()
    if (out / svg).is_file():
        links.append(f'<a href="{html.escape(svg)}">SVG</a>')
    return (f'<figure id="fig-{ident}" data-short="{html.escape(short, quote=True)}">'
            f'<img alt="{html.escape(short, quote=True)}" src="data:image/png;base64,{data}">'
            f"<figcaption><b>Figure ⟦fig-{ident}⟧.</b> {caption} "
            f'<span class="files">({" · ".join(links)})</span></figcaption></figure>')


def _ref(ident: str) -> str:
    """A cross-reference to one of this page's figures or tables ('fig-runtime')."""
    word = "Figure" if ident.startswith("fig-") else "Table"
    return f'<a href="#{ident}">{word} ⟦{ident}⟧</a>'


def _h3(ident: str, title: str) -> str:
    return f'<h3 id="{ident}">{title}</h3>'


def _sampling_words(s: dict[str, Any] | None) -> str:
    """A SamplerSettings dict in words: 'reverse DDIM, 10 steps', 'annealed MALA, 10 levels x 4 steps'."""
    if not s:
        return "–"
    if s.get("sampler") == "reverse":
        return f"reverse {str(s.get('method', '')).upper()}, {s.get('steps')} steps"
    name = {"mala": "MALA", "ula": "ULA", "hmc": "HMC", "uha": "UHA"}.get(str(s.get("sampler")), str(s.get("sampler")))
    return f"annealed {name}, {s.get('steps')} levels × {s.get('mcmc_steps')} steps"


# --- sections --------------------------------------------------------------------------------

def _overview(r: dict[str, Any]) -> Section:
    s = r["solve"]
    n05 = s.get("n_tw_ge_1_05") or 0
    proven = s.get("n_tw_ge_1_05_proven_infeasible") or 0

    def share(rate: float | None, n: int) -> _H:
        return _H(_of(round(rate * n), n) if rate is not None and n else "–")

    rows = [["converged, problems with thrust-to-weight T/W ≥ 1.05", share(s.get("converged_rate_tw_ge_1_05"), n05), "–"],
            ["… not counting those proven infeasible",
             share(s.get("converged_rate_tw_ge_1_05_excluding_proven_infeasible"), n05 - proven), "–"],
            ["median SCvx iterations (converged solves)", s["iterations_converged"]["median"], "–"],
            ["median wall time per converged solve", _H(_sec(s["wall_s_converged"]["median"])),
             _H(f"4.2 s (one trajectory, {_paper('fig:samplingruntime')})")]]
    text = (f"<p>{s['n_problems']} cold-started SCvx solves of held-out problems 0–{s['n_problems'] - 1} "
            f"(seed {s['seed']}, conic solver {html.escape(str(s['solver']))}): {_statuses(s['statuses'])}. "
            f"Median time split of a converged solve: "
            + ", ".join(f"{k} {_sec(v)}" for k, v in (s.get("time_split_median_s") or {}).items()) + ".</p>")
    return Section("Optimizer alone (cold starts, held-out problems)", anchor="optimizer", html=
                   _table(["metric", "this project", "paper"], rows, ident="cold",
                          caption="The optimizer alone: cold-started SCvx on held-out problems (the one-time "
                                  "set-up of the first solve not counted).", short="Cold-started SCvx") + text)


def _warm_section(r: dict[str, Any]) -> Section:
    w = r["warmstart"]
    c, h = w["cold"], w["warm"]
    ratios = w.get("ratios") or {}
    drawn = f"{w['samples']} {html.escape(str(w['sampler']))} samples" + (f" of {w['steps']} steps" if w.get("steps") else "")
    rows = [["converged (T/W ≥ 1)", _H(_of(c["converged"], c["n_tw_ge_1"])), _H(_of(h["converged"], h["n_tw_ge_1"])),
             "warm ≥ cold", (h["converged_rate"] or 0) >= (c["converged_rate"] or 0)],
            ["median SCvx iterations (converged; warm: all tries)", c["iterations_median"], h["iterations_median"],
             "warm ≤ 0.5 × cold", bool(ratios and ratios["iterations"] <= 0.5)],
            ["median wall time (converged; warm: sampling included)", _H(_sec(c["wall_median_s"])),
             _H(_sec(h["wall_median_s"])), "warm ≤ 0.7 × cold", bool(ratios and ratios["wall"] <= 0.7)],
            ["land end to end, median", None, _H(_sec(h["wall_median_s"])), "≤ 0.3 s",
             bool(h["wall_median_s"] is not None and h["wall_median_s"] <= 0.3)],
            ["fallbacks to a cold start", None, h.get("fallbacks"), "", None]]
    if "wall_paired_median" in ratios:
        rows.insert(3, ["warm / cold wall time of the same problem, median", None, ratios["wall_paired_median"],
                        "(reported)", None])
    extra = ""
    if "t_f_warm_vs_cold" in w:
        t = w["t_f_warm_vs_cold"]
        extra = (f"<p>Final time t<sub>f</sub> of the warm and cold solutions of the same problem: median relative "
                 f"difference {_signed_pct(t['median_relative'])}; the warm solution is lower in "
                 f"{_pct(t['fraction_warm_lower'])} of the {t['n']} problems both solved.</p>")
    caption = (f"Cold SCvx against <code>land</code> (TrajDiffuser warm start: the best-ranked of {drawn}, "
               f"projected onto the dynamics, with a cold fallback) on problems 0–{w['n'] - 1} of held-out seed "
               f"{w['seed']} (the model was trained on seed {html.escape(str(w.get('trained_on_seed')))}).")
    return Section(f"Does the warm start pay? ({w['n']} held-out problems, {w['samples']} samples each)",
                   _table(["metric", "cold", "warm (land)", "target", "target met"], rows, ident="warm",
                          caption=caption, short="Cold SCvx vs land (warm start)") + extra, anchor="warm-start")


def _landing_section(r: dict[str, Any], out: Path) -> Section:
    L = r["landing"]
    if L.get("index") is None:
        return Section("One landing: warm-started vs cold",
                       f"<p><code>land</code> converged on none of held-out problems 0–{L['candidates'] - 1}; "
                       f"no landing figure.</p>", anchor="landing")
    how = L.get("sampling") or {}
    steps = f" ({how['steps']} steps)" if how.get("steps") and how.get("sampler") != "distilled" else ""
    project = f" (those tried projected onto the dynamics, {how['project']} Gauss–Newton steps)" \
        if how.get("project") else ""
    tried = L.get("tried") or []
    start = ("none of the tried warm starts converged and it fell back to a cold start" if L["fallback"]
             else f"the {_ordinal(len(tried))} warm start tried converged")
    cold = L.get("cold") or {}
    text = (f"<p>Held-out problem {L['index']} of seed {L['seed']} (T/W = {_num(L['thrust_to_weight'])}): "
            f"<code>land</code> drew {how.get('samples')} warm starts with the {html.escape(str(how.get('sampler')))} "
            f"sampler{steps}{project}, ranked them by dynamics defect plus constraint violation, and warm-started "
            f"SCvx from the best; {start}. Result: {STATUS_WORDS.get(L['status'], L['status'])}, "
            f"{L['iterations']} SCvx iterations, t<sub>f</sub> = {_num(L['t_f'], 5)}, final mass {_num(L['m_final'], 4)}, "
            f"{_sec(L['wall_s'])} end to end ({_sec(L['sample_s'])} sampling, {_sec(L['solve_s'])} solving; "
            f"once-per-process start-up not counted). The cold start of the same problem: "
            f"{STATUS_WORDS.get(cold.get('status'), cold.get('status'))}, {cold.get('iterations')} iterations, "
            f"t<sub>f</sub> = {_num(cold.get('t_f'), 5)}, {_sec(cold.get('wall_s'))}.</p>")
    panels = ("the flight path in the inertial frame with the thrust plumes at the nodes (left); mass, velocity, "
              "attitude quaternion, angular rate, thrust and gimbal / tilt angle over time, the problem's bounds "
              "dashed (right)")
    figs = _figure(out, "landing_warm.png", "landing-warm",
                   f"The trajectory <code>land</code> returns for held-out problem {L['index']}, warm-started by "
                   f"TrajDiffuser: {panels}.", "land on a held-out problem, warm-started")
    figs += _figure(out, "landing_cold.png", "landing-cold",
                    f"The same problem solved from a cold start (the optimizer alone), same panels: the warm start "
                    f"saves iterations and reaches the same optimum (t<sub>f</sub> {_num(L['t_f'], 5)} warm, "
                    f"{_num(cold.get('t_f'), 5)} cold).", "the same problem, cold start")
    return Section("One landing: warm-started vs cold", text + figs, anchor="landing")


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _ordinal(n: int) -> str:
    return {1: "first", 2: "second", 3: "third"}.get(n, f"{n}th")


GROUP_NAMES = {"r": "position r", "v": "velocity v", "q": "attitude quaternion q", "omega": "angular rate ω",
               "m": "mass m"}


def _variant_name(name: str) -> str:
    if name.startswith("ddim, projected"):
        return f"DDIM, then projected onto the dynamics ({EVAL_PROJECT} Gauss–Newton steps)"
    if name.startswith("distilled"):
        return "distilled sampler (one network pass; land's)"
    return name


def _quality_section(r: dict[str, Any], out: Path) -> Section:
    q = r["samples"]
    groups = list(q["dynamics_violation"])
    last = q.get("last_interval", {})  # reports written before it was measured have none
    rows = [[GROUP_NAMES.get(g, g), v["diffusion_mean"], v["straight_line_mean"], v["ratio"], v["meets_target"],
             last.get(g, {}).get("vs_straight_line_mean")]
            for g, v in q["dynamics_violation"].items()]
    t = q["t_f_relative_error"]
    n = q["n_problems"] * q["samples_per_problem"]
    how = f"{q['sampler'].upper()}, {q['steps']} steps" if q.get("steps") else str(q["sampler"])
    if q.get("sampler") == "ddim":
        from ..sampling_plan import DDIM_SPACING, DDIM_STEPS, GUIDANCE, GUIDANCE_BELOW

        # reports written before the limit existed hold no key: guided at every level
        below = q.get("guidance_below")
        default = ((q.get("steps"), q.get("spacing"), q.get("guidance"), below)
                   == (DDIM_STEPS, DDIM_SPACING, GUIDANCE, GUIDANCE_BELOW))
        how += (f" spaced by the power {_num(q.get('spacing'))}, guidance {_num(q.get('guidance'))}"
                + (f" at the levels t ≤ {below}" if below is not None and q.get("guidance") else "")
                + (": the model's default" if default else ""))
    first, spread = q["first_interval"], q["spread"]
    text = (f"<p>{q['n_problems']} held-out problems × {q['samples_per_problem']} conditioned samples ({how}). "
            f"Median relative error of the sampled t<sub>f</sub> against the optimizer's: {_pct(t['median'])} "
            f"(target ≤ {_pct(t['target'])}: {_cell(q['t_f_target_met'])}; within it for "
            f"{_pct(t['fraction_within_target'])} of the problems); the first interval (from the inpainted initial "
            f"state) violates the dynamics {_num(first['median'])}× as much as the others, median over the problems "
            f"(target ≤ {_num(first['target'])}×: {_cell(first['meets_target'])}); one problem's draws spread "
            f"{_num(spread['draws_per_problem'])} (per-entry std, scaled units) against "
            f"{_num(spread['optima_across_problems'])} for the optima of different problems; quaternion-norm error "
            f"|‖q‖ − 1|, mean {_num(q['quaternion_norm_error']['mean'])}; "
            f"samples whose mass increases somewhere: {_pct(q['mass_increase_fraction'])}.</p>")
    variants = [["DDIM (the model alone)", *(v["ratio"] for v in q["dynamics_violation"].values()),
                 _H(_pct(t["median"]))]]
    for name, v in r.get("sample_variants", {}).items():
        variants.append([_variant_name(name), *(g["ratio"] for g in v["dynamics_violation"].values()),
                         _H(_pct(v["t_f_relative_error"]["median"]))])
    from .samples import VIOLATION_RATIO_TARGET

    table1 = _table(["state group", "TrajDiffuser sample", "straight-line guess", "ratio",
                     f"ratio ≤ {_num(VIOLATION_RATIO_TARGET)}", "last interval ÷ straight line"], rows,
                    ident="violation", short="Dynamics violation per state group",
                    caption="Dynamics violation of TrajDiffuser's samples per state group: mean of "
                            "|x<sub>k+1</sub> − F(x<sub>k</sub>, u; t<sub>f</sub>)| over samples and intervals "
                            "(each sample propagated with its problem's constants), against the straight-line "
                            f"guess of the same problems; the target is a ratio ≤ {_num(VIOLATION_RATIO_TARGET)} "
                            "in every group. The last column is the samples' mean over the last interval alone "
                            "(into the final conditions), in units of the straight line's mean per interval: "
                            "where the states are simulated from the thrust, all of a sample's defect is there.")
    table2 = _table(["sampling", *(GROUP_NAMES.get(g, g) for g in groups), _H("median t<sub>f</sub> error")], variants,
                    ident="variants", short="Violation ratio by sampler",
                    caption="Violation ratio (sample / straight-line guess) per state group, and the median "
                            "relative t<sub>f</sub> error, by how the samples are drawn (same problems and seeds).")
    figs = _figure(out, "samples/dynamics_violation.png", "violation",
                   f"Dynamics violation of each state variable at each node: mean (line) and ± one standard "
                   f"deviation (band) over the valid ones of the {n} samples of {_ref('tab-violation')}, and the "
                   f"straight-line guess's mean (dashed); cf. {_paper('fig:constraint_violation')}.",
                   "Dynamics violation per variable and node")
    figs += _figure(out, "samples/comparison.png", "comparison",
                    f"One TrajDiffuser sample (colour) for each of the {q['n_problems']} held-out problems against "
                    f"the optimizer's solution of that problem (black dashed): position in 3-D, and the mass, "
                    f"velocity, quaternion, angular-rate and thrust components over time; cf. the paper's Figures "
                    f"3–8 (samples against optimizer trajectories, one figure per state group).",
                    "TrajDiffuser samples vs the optimizer")
    return Section("Sample quality (physical units)", table1 + text + table2 + figs, anchor="sample-quality")


OPTIMALITY_COLUMNS = {"paper": "paper protocol (unconditional)",
                      "paper_vehicle": "paper protocol, samples conditioned on the widest-bound vehicle",
                      "paper_data": "paper protocol, the data itself: the optimizer's solutions of problems of "
                                    "the paper's distribution, solved as the dataset's are, in the samples' place "
                                    "(what a model that draws the data exactly is expected to score)",
                      "conditional": "conditional (held-out problems)",
                      "conditional_projected": f"conditional, projected ({EVAL_PROJECT} steps)",
                      "paper_distilled": "paper protocol, each trajectory redrawn by the distilled sampler "
                                         "for the problem its DDIM sample poses",
                      "conditional_distilled": "conditional, distilled sampler (land's)"}
# the paper's variable names (its Table 4) and this project's rows
VARIABLE_NAMES = {"M": "mass m", "Z": "altitude r<sub>up</sub>", "X": "position r<sub>2</sub>",
                  "Y": "position r<sub>3</sub>", "Vz": "velocity v<sub>up</sub>", "Vx": "velocity v<sub>2</sub>",
                  "Vy": "velocity v<sub>3</sub>", "q0": "quaternion q<sub>0</sub> (scalar)",
                  "q1": "quaternion q<sub>1</sub>", "q2": "quaternion q<sub>2</sub>", "q3": "quaternion q<sub>3</sub>",
                  "wx": "angular rate ω<sub>2</sub>", "wy": "angular rate ω<sub>3</sub>",
                  "Tz": "thrust T<sub>1</sub> (body axis)", "Tx": "thrust T<sub>2</sub>", "Ty": "thrust T<sub>3</sub>"}


def _optimality_section(r: dict[str, Any]) -> Section:
    """One MSE column per protocol measured, '*' where a value is not below the paper's."""
    from ..problem import PAPER_DISTRIBUTION
    from .paper import WIDEST_BOUNDS

    runs = {key: r["optimality"][key] for key in OPTIMALITY_COLUMNS if key in r["optimality"]}
    names = list(next(iter(runs.values()))["table"])
    letters = {key: chr(ord("A") + i) for i, key in enumerate(runs)}

    def cell(run: dict, name: str) -> str:
        row = run["table"][name]
        return _H("–" if row["mse"] is None else _num(row["mse"]) + ("" if row["below_paper"] else " *"))

    rows = [[_H(f"{html.escape(name)}: {VARIABLE_NAMES.get(name, '')}"), runs[next(iter(runs))]["table"][name]["paper_mse"],
             *(cell(run, name) for run in runs.values())] for name in names]
    rows.append(["all below the paper's", "", *("yes" if run["all_below_paper"] else "no" for run in runs.values())])

    def pair(run: dict, sample: str, optimum: str) -> str:
        tt = run.get("thrust_and_time")
        return _H("–" if tt is None else f"{_num(tt[sample])} / {_num(tt[optimum])}")

    # where the thrust rows' MSE comes from (evaluate/paper._thrust_and_time)
    rows.append(["mean |T|: samples / optima", "",
                 *(pair(run, "thrust_norm_sample_mean", "thrust_norm_optimum_mean") for run in runs.values())])
    rows.append([_H("mean t<sub>f</sub>: samples / optima"), "",
                 *(pair(run, "t_f_sample_mean", "t_f_optimum_mean") for run in runs.values())])
    def solved(run: dict) -> str:  # the data protocol: how the seed's problems were solved
        d = run.get("data")
        return "" if d is None else (f"the optimizer solved {run['n_samples']} of the seed's {d['n_problems']} "
                                     f"problems ({_statuses(d['statuses'])}); ")

    protocols = "".join(f"<li><b>{letters[key]}</b>: {html.escape(OPTIMALITY_COLUMNS[key])}; {solved(run)}"
                        f"{run['n_converged']} of {run['n_samples']} samples re-converged "
                        f"({_statuses(run['statuses'])}).</li>" for key, run in runs.items())
    caption = (f"Degree of optimality, as in {_paper('tab: MSE')}: mean squared error over the K nodes between a "
               f"sample and the local optimum SCvx reaches warm-started from it, per variable (the paper's names), "
               f"averaged over the re-converged samples, for each protocol A–{letters[list(runs)[-1]]} below. "
               f"* : not below the paper's value. In the paper protocols the optimum is posed with the widest "
               f"bounds (T<sub>max</sub> {_num(WIDEST_BOUNDS['T_max'])}: a minimum-time landing near full thrust), "
               f"while an unconditional sample flies the vehicle it drew (T<sub>max</sub> uniform in "
               f"{_num(PAPER_DISTRIBUTION.T_max[0])}–{_num(PAPER_DISTRIBUTION.T_max[1])}); the last two rows show "
               f"the gap, which conditioning on the widest-bound vehicle narrows but does not close. The data "
               f"itself (its column) is what a model that draws the data exactly is expected to score: where it is "
               f"not below the paper's value, a faithful model is not expected to be either (an estimate over the "
               f"re-converged cases, with their sampling error).")
    return Section(f"Degree of optimality ({_paper('tab: MSE')}): sample vs the optimum warm-started from it",
                   _table(["variable", "paper MSE", *(f"{letters[k]}" for k in runs)], rows, ident="mse",
                          caption=caption, short="Degree of optimality (MSE per variable)")
                   + f"<p>Protocols:</p><ul>{protocols}</ul>", anchor="optimality")


def _runtime_section(r: dict[str, Any], out: Path) -> Section:
    rt = r["runtime"]
    repeats = rt.get("repeats", 1)

    def timed(row: dict, key: str) -> _H:
        if row.get(key) is None:
            return _H("–")
        reps = row.get(f"{key}_repeats")
        spread = f" ({_num(min(reps))}–{_num(max(reps))})" if reps and len(reps) > 1 else ""
        return _H(f"{_sec(row[key])}{spread}")

    ddpm = any(x.get("diffusion_ddpm_s") is not None for x in rt["rows"])
    rows = [[x["n"], timed(x, "diffusion_ddim_s"), *([timed(x, "diffusion_ddpm_s")] if ddpm else []),
             timed(x, "optimizer_sequential_s"), timed(x, "optimizer_pool_s"), _H(_sec(x["paper_diffusion_s"])),
             _H(_sec(x["paper_optimizer_s"]))] for x in rt["rows"]]
    how = (f"median of {repeats} runs, the fastest and slowest in brackets" if repeats > 1 else "one run")
    caption = (f"Wall time to produce n trajectories ({how}): TrajDiffuser's sampling (one batch, unconditional) "
               f"against the optimizer, sequential cold starts in this process and the dataset generator's "
               f"{rt['workers']}-process pool (process start-up and writing the store included); the paper's values "
               f"from its {PAPER_NUMBERS['fig:samplingruntime']}.")
    conv = ", ".join(f"{x['optimizer_sequential_converged']} of {x['n']}" for x in rt["rows"])
    text = f"<p>Sequential cold solves converged: {conv} (problems of seed {rt['seed']}).</p>"
    point = (f"each measured point is the median of {repeats} runs, with a bar from the fastest to the slowest "
             f"and each run as a dot" if repeats > 1 else "each point is one run")
    fig = _figure(out, "runtime.png", "runtime",
                  f"The times of {_ref('tab-runtime')} against the number of trajectories, log-log: {point}; the "
                  f"paper's values dashed (cf. {_paper('fig:samplingruntime')}).", "Runtime: diffusion vs optimizer")
    return Section(f"Runtime ({_paper('fig:samplingruntime')})",
                   _table(["trajectories", "TrajDiffuser DDIM", *(["TrajDiffuser DDPM (1000 steps)"] if ddpm else []),
                           "SCvx sequential",
                           f"SCvx, {rt['workers']} processes", "paper: diffusion", "paper: optimizer"], rows,
                          ident="runtime", caption=caption, short="Runtime") + text + fig, anchor="runtime")


STC_SET_NAMES = {"alone": "TrajDiffuser alone", "product": "product with the STC energy",
                 "negation": "negation of the STC energy", "product_mcmc": "product, annealed MCMC",
                 "negation_mcmc": "negation, annealed MCMC"}
WARM_KIND_NAMES = {"cold": "cold start (optimizer alone)", "uncomposed": "TrajDiffuser sample (uncomposed)",
                   "negation:stc_aoa": "negation with the STC (C-TrajDiffuser)",
                   "product:stc_aoa": "product with the STC (C-TrajDiffuser)"}
DRAG_METRIC_NAMES = {"max_horizontal_distance": "largest horizontal distance from the pad",
                     "horizontal_path_length": "horizontal path length",
                     "max_speed": "largest speed |v|", "max_horizontal_speed": "largest horizontal speed"}
TARGET_NAMES = {"product_mcmc_violation_le_1pct": "product + annealed MCMC: STC violated at ≤ 1 % of the nodes",
                "negation_violation_le_0.6pct": "negation: STC violated at ≤ 0.6 % of the nodes (the paper's 0.6 %)",
                "dynamics_ratio_le_1.2": "composed samples' dynamics violation ≤ 1.2 × TrajDiffuser alone "
                                         "(the worst of product, negation, product + MCMC)",
                "composed_fewer_iterations": "SCvx with the STC: fewer median iterations from a composed sample "
                                             "than from an uncomposed one (problems all starts solved)"}


def _target_value(key: str, value: Any) -> str:
    if isinstance(value, dict):
        return ", ".join(f"{html.escape(str(k))} {_num(v)}" for k, v in value.items())
    if "pct" in key:
        return f"{_num(value)} %"
    if "ratio" in key:
        return _ratio(value)
    return _num(value) if isinstance(value, (int, float)) else html.escape(str(value))


def _compose_section(r: dict[str, Any], out: Path) -> Section:
    c = r["compose"]
    parts = [_h3("stc-violation", "State-triggered constraint: violation by composed samples")]
    for key, title in (("stc", "the paper's trigger speed"), ("stc_stress", "a lower trigger speed")):
        s = c[key]
        rows = [[STC_SET_NAMES.get(name, name) + ("" if "mcmc" not in name else f" ({_sampling_words(row.get('sampling'))})"),
                 _H(f"{_num(row['violation_percent'])} %"),
                 _H("–" if row.get("paper_percent") is None else f"{_num(row['paper_percent'])} %"),
                 row["dynamics_violation"]["mean"], row["dynamics_ratio_to_alone"],
                 _H(_pct(row.get("mean_accept"))) if row.get("mean_accept") is not None else None,
                 _H(_sec(row["wall_s"]))] for name, row in s["rows"].items()]
        reverse = _sampling_words(s["rows"]["alone"].get("sampling"))
        va = f"V<sub>α</sub> = {_num(s['V_alpha'])}"
        why = ("" if key == "stc" else " At the paper's V<sub>α</sub> = 2 this model's samples rarely trigger the "
               "STC; at this lower trigger speed TrajDiffuser alone violates it about as often as the paper's did.")
        parts.append(_table(["set", "nodes violating the STC", "paper", "dynamics violation (mean)",
                             "relative to TrajDiffuser alone", "MCMC acceptance", "sampling time"], rows,
                            ident=key.replace("_", "-"), short=f"STC violation, V_alpha = {s['V_alpha']:g}",
                            caption=f"Share of the nodes of {s['n']} unconditional samples (seed {s['seed']}, the same "
                                    f"x<sub>T</sub> for every set; {reverse}) where the velocity-triggered "
                                    f"angle-of-attack STC ({va}, {title}; angle of attack ≤ "
                                    f"{_num(s['alpha_max_deg'])}° when |v| &gt; V<sub>α</sub>) is violated, with "
                                    f"each set's dynamics violation; the paper's shares from its Figures 11–13.{why}"))
        parts.append(_figure(out, f"compose/stc_violation{'' if key == 'stc' else '_stress'}.png",
                             f"stc{'' if key == 'stc' else '-stress'}",
                             f"Altitude against horizontal distance of the {s['n']} samples of "
                             f"{_ref('tab-' + key.replace('_', '-'))} ({va}), one panel per set: red, the nodes "
                             f"violating the STC; hollow, the nodes where it is triggered and satisfied. Cf. "
                             f"{_paper('fig:generated_trajectories_position_statetriggered')} (alone), "
                             f"{PAPER_NUMBERS['fig:generated_trajectories_prodcomp_statetriggered']} (product) and "
                             f"{PAPER_NUMBERS['fig:generated_trajectories_prodcomp_statetriggeredneg']} (negation).",
                             f"STC violation by set, V_alpha = {s['V_alpha']:g}"))
    parts.append(_h3("stc-warm", "SCvx with the STC enabled, warm-started from composed samples"))
    for key in ("stc_warm_start", "stc_warm_start_stress"):
        w = c[key]
        rows = [[WARM_KIND_NAMES.get(kind, kind), _H(_of(v["converged"], v["n"])), v["iterations_median"],
                 w["paired_iterations_median"].get(kind), _H(_sec(v["wall_median_s"]))]
                for kind, v in w["summary"].items()]
        parts.append(_table(["start", "converged", "median iterations",
                             f"paired median iterations ({_plural(w['n_paired'], 'problem')})", "median wall time"], rows,
                            ident=key.replace("_", "-"), short=f"SCvx with the STC, V_alpha = {w['V_alpha']:g}",
                            caption=f"SCvx with the STC enabled (V<sub>α</sub> = {_num(w['V_alpha'])}) on "
                                    f"{w['n_problems']} held-out problems (seed {w['seed']}), started cold or from "
                                    f"the best-ranked of {w['samples']} samples of each kind "
                                    f"({_sampling_words(w.get('sampling'))}; no fallback); the paired median counts "
                                    f"the {_plural(w['n_paired'], 'problem')} every start solved. The STC is triggered at "
                                    f"{_pct(w['triggered_fraction'])} of the cold solutions' nodes."))
    b = c["bound"]
    parts.append(_h3("bound", f"Composition error bound ({_paper('eq: bound')})"))
    parts.append(_table(["diffusion steps T", f"bound, d = {b['d']} (this model's image size)", "bound, d = 2 (the paper's)"],
                        [[row["T"], row["bound"], row["bound_paper_d2"]] for row in b["rows"]], ident="bound",
                        short="Composition error bound",
                        caption=f"The bound of {_paper('eq: bound')} on the score error of the composed reverse "
                                f"process, summed over the T steps of a cosine schedule, for N = {b['N']} composed "
                                f"models, with Tr Var(x<sub>0</sub>) = {_num(b['trace_var_x0'])} from "
                                f"{b['n_optimizer']} optimizer trajectories and Tr Var<sub>q<sub>0</sub></sub>"
                                f"(x<sub>0</sub>) = {_num(b['trace_var_q0'])} from {b['n_samples']} samples (in the "
                                f"model's scaled space)."))
    parts.append(_figure(out, "compose/bound.png", "bound",
                         f"The per-step terms of the bound of {_ref('tab-bound')} against the diffusion step t, for "
                         f"T = 200, 400, 600 and 800 (log scale); cf. {_paper('fig:boundplot')}.",
                         "Composition error bound per step"))
    d = c["drag"]
    parts.append(_h3("drag", "Product with the 3-DoF drag model"))
    rows = [[DRAG_METRIC_NAMES.get(k, k.replace("_", " ")), d["alone"]["metrics"][k], d["product_drag"]["metrics"][k],
             _H(_signed_pct(v))] for k, v in d["relative_change"].items()]
    parts.append(_table(["metric (mean over samples)", "TrajDiffuser", "× drag model (C-TrajDiffuser)",
                         "relative change"], rows, ident="drag", short="Product with the drag model",
                        caption=f"TrajDiffuser alone against its product with the 3-DoF drag model: means over "
                                f"{d['n']} unconditional samples (seed {d['seed']}, {_sampling_words(d.get('sampling'))})."))
    parts.append(_figure(out, "compose/drag_positions.png", "drag-positions",
                         f"Positions of the {d['n']} samples of {_ref('tab-drag')} (r<sub>up</sub> up), TrajDiffuser "
                         f"alone (left) and its product with the drag model (right); cf. {_paper('fig:drag')}.",
                         "Positions, alone vs with drag"))
    parts.append(_figure(out, "compose/drag_velocity.png", "drag-velocity",
                         f"Speed |v| over time of the same samples; cf. {_paper('fig:dragvel')}.",
                         "Speeds, alone vs with drag"))
    parts.append(_h3("compose-targets", "Targets"))
    parts.append(_table(["target", "measured", "met"],
                        [[TARGET_NAMES.get(k, k.replace("_", " ")), _H(_target_value(k, v["value"])), v["met"]]
                         for k, v in c["targets"].items()], ident="compose-targets", short="Composition targets",
                        caption=f"The composition issue's targets (paper trigger speed V<sub>α</sub> = "
                                f"{_num(c['stc']['V_alpha'])})."))
    return Section("C-TrajDiffuser: composition at sampling time", "".join(parts), anchor="compose")


def _provenance_section(r: dict[str, Any]) -> Section:
    m = r["model"]
    net, data, train = m.get("net") or {}, m.get("dataset") or {}, m.get("train") or {}
    b = BUDGETS.get(r["budget"], {})
    rows = [["network", f"{net.get('arch')}, channels {', '.join(str(x) for x in net.get('dims') or [])}, "
                        f"K = {net.get('K')} nodes"],
            ["training data", f"{data.get('path')}: {_count(data.get('n_train'))} training and "
                              f"{_count(data.get('n_val'))} validation trajectories of seed {data.get('root_seed')}"],
            ["data fingerprint", str(data.get("fingerprint"))],
            ["training", _H(f"{_count(train.get('step'))} steps, validation loss {_num(train.get('val_loss'))}")],
            ["machine", f"{_machine(r)}; {r['machine'].get('platform')}"],
            ["budget", f"{r['budget']}: " + ", ".join(f"{k.replace('_', ' ')} {_plain(v)}" for k, v in b.items())],
            ["files", "report.json (every number on this page), one PNG and one SVG per figure, the held-out store "
                      f"heldout-seed{HELDOUT_SEED}/, samples*/evaluation.json, compose/compose.json"]]
    return Section("Provenance", _table(["item", "value"], rows), anchor="provenance")


def _plain(v: Any) -> str:
    """A budget value in words: (1, 10) -> '1, 10', True -> 'yes'."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (tuple, list)):
        return ", ".join(str(x) for x in v)
    return str(v)
