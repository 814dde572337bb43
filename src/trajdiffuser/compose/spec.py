"""Composition specs: what `--compose` on `sample` and `land` (and spec files) describe.

A spec is a tree. A leaf names one energy, an inner node combines its terms:

    {"op": "product", "terms": [{"energy": "model"}, {"energy": "stc_aoa", "lam": 10}]}
    {"op": "negation", "alpha0": 1.3, "alpha1": 0.3,
     "terms": [{"energy": "model"}, {"energy": "stc_aoa"}]}          # E1 as the satisfied amount
    {"op": "mixture", "terms": [..., ...], "weights": [0.7, 0.3]}

Leaves ("energy": ...):
    model         the TrajDiffuser being sampled (conditioned on the problem, if there is one)
    drag          the 3-DoF drag model ("model": MODEL_DIR, default the shipped one); rows r, v, T
    stc_aoa       the velocity-triggered angle-of-attack STC: V_alpha, alpha_max_deg (default the
                  problem's STC, else the paper's 2 and 10 deg), lam (10), form (min | cstc),
                  satisfied (use the satisfied amount, Eq. statetrigenergyneg; default: true as
                  the second term of a negation, false elsewhere), cap (the satisfied amount
                  counts up to this, default 0.5; "none" is the paper's uncapped form)
    thrust_bounds T_min, T_max (default: the problem's), lam
    gimbal        delta_max_deg (default: the problem's), lam
    glideslope    gamma_deg (default: the problem's glideslope_deg), lam
    max_time      t_f_max (required), lam
    dynamics      the 6-DoF equations of motion, |x_k+1 - F(x_k, u; t_f)| <= tol per state and
                  interval (compose/dynamics.py; the problem's constants, else the paper's):
                  lam (0.1), tol (0), substeps (RK4 steps per interval, 2)
Any node may carry "weight" (its weight in a product or mixture; default 1).

Shorthands on the CLI: `product:stc_aoa`, `negation:stc_aoa`, `product:drag`,
`product:dynamics`, and `product:stc_aoa,drag` (several terms). Anything else is a path to a .json or .toml file
holding one tree (a TOML file puts it at top level, or under [compose]).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..checks import is_int
from ..errors import UserError, excerpt
from ..problem import Problem
from .constraints import gimbal, glideslope, max_time, stc_aoa, thrust_bounds
from .energy import ConstraintEnergy, Energy, Mixture, ModelEnergy, Negation, OnEstimate, Product, SharedEps

OPS = ("product", "mixture", "negation")
# The satisfied amount of a negated constraint counts up to DEFAULT_CAP (physical units; a speed
# margin for the STC). The paper's Eq. statetrigenergyneg is uncapped ("cap": "none"): its
# energy falls without bound as the margin grows, and it pushed samples so far that their
# dynamics violation grew 6x (docs/journal.md); with the cap it stops once satisfied.
DEFAULT_CAP = 0.5
# lambda of a constraint energy unless the spec gives one. The dynamics energy sums squared
# defects over all 14 x 19 entries: at lambda 10 it swamped the model's score and multiplied
# the violation ~20x; 0.1 was the best of 0.01 / 0.1 / 1 / 10 measured (docs/journal.md).
DEFAULT_LAM = {"dynamics": 0.1}
CONSTRAINTS = ("stc_aoa", "thrust_bounds", "gimbal", "glideslope", "max_time", "dynamics")
LEAVES = ("model", "drag", *CONSTRAINTS)
SHORTHANDS = ("product:stc_aoa", "negation:stc_aoa", "product:drag", "product:dynamics")
_COMMON = {"energy", "weight"}
_LEAF_KEYS = {
    "model": set(), "drag": {"model"},
    "stc_aoa": {"V_alpha", "alpha_max_deg", "lam", "form", "satisfied", "cap"},
    "thrust_bounds": {"T_min", "T_max", "lam", "satisfied", "cap"}, "gimbal": {"delta_max_deg", "lam", "satisfied", "cap"},
    "glideslope": {"gamma_deg", "lam", "satisfied", "cap"}, "max_time": {"t_f_max", "lam", "satisfied", "cap"},
    "dynamics": {"lam", "tol", "substeps"},
}
_OP_KEYS = {"product": {"op", "terms", "weight"}, "mixture": {"op", "terms", "weights", "weight", "temperature"},
            "negation": {"op", "terms", "alpha0", "alpha1", "weight"}}


MAX_DEPTH = 16  # nested operators; a real composition is 2-3 deep, a deeper one is a mistake or an attack


class ComposeError(UserError):
    """A composition spec that cannot be built; the message names the field."""


@dataclass
class Composition:
    energy: Energy
    spec: dict[str, Any]  # the tree it was built from (JSON-friendly, for reports)
    uses_drag: bool

    @property
    def label(self) -> str:
        return describe(self.spec)


def parse_spec(text: str) -> dict[str, Any]:
    """A `--compose` value (shorthand or spec file path) -> a spec tree."""
    text = text.strip()
    if ":" in text and not Path(text).suffix.lower() in (".json", ".toml"):
        op, _, names = text.partition(":")
        terms = [n.strip() for n in names.split(",") if n.strip()]
        if op not in ("product", "negation", "mixture") or not terms:
            raise ComposeError(f"composition '{excerpt(text)}' is not known (allowed: {', '.join(SHORTHANDS)}, "
                               f"op:term[,term...] with op in {', '.join(OPS)}, or a .json / .toml spec file)")
        for name in terms:
            if name not in LEAVES or name == "model":
                raise ComposeError(f"composition '{excerpt(text)}': term {excerpt(name)} is not known (allowed: "
                                   f"{', '.join(n for n in LEAVES if n != 'model')})")
        if op == "negation" and len(terms) != 1:
            raise ComposeError(f"composition '{excerpt(text)}': negation takes exactly one term (the model is negated by it)")
        spec = {"op": op, "terms": [{"energy": "model"}] + [{"energy": n} for n in terms]}
        if op == "negation":
            spec.update(alpha0=1.3, alpha1=0.3)
        return spec
    return load_spec_file(Path(text))


def load_spec_file(path: Path) -> dict[str, Any]:
    from ..jsonio import loads_user_json, read_text_file

    if not path.is_file():
        raise ComposeError(f"composition {excerpt(str(path))}: no such spec file (and not one of {', '.join(SHORTHANDS)})")
    if path.suffix.lower() not in (".json", ".toml"):
        raise ComposeError(f"composition {path}: spec files must end in .json or .toml")
    text = read_text_file(path, "composition spec", error=ComposeError)
    if path.suffix.lower() == ".json":
        doc = loads_user_json(text, f"composition {path}", error=ComposeError)
    else:
        try:
            doc = tomllib.loads(text)
        except (tomllib.TOMLDecodeError, RecursionError) as exc:
            raise ComposeError(f"composition {path}: not valid TOML ({str(exc)[:80]})") from None
        doc = doc.get("compose", doc)
    if not isinstance(doc, dict):
        raise ComposeError(f"composition {path}: the spec must be an object (a node with 'op' or 'energy')")
    return doc


def build(spec: dict[str, Any], model, problem: Problem | None, n: int, drag_model=None,
          guidance: float = 0.0) -> Composition:
    """The Energy of a spec tree for sampling `n` trajectories (of `problem`, or unconditional).

    `drag_model` is a loaded drag TrajDiffuser to use for "drag" leaves without a "model" path
    (loaded from the shipped one if None). `guidance`: of the "model" leaves (ModelEnergy; a
    draw's plan decides it, sampling_plan.resolve_plan)."""
    builder = _Builder(model, problem, n, drag_model, guidance)
    energy = builder.node(spec, "compose", second_of_negation=False)
    return Composition(energy, spec, builder.uses_drag)


def describe(spec: dict[str, Any]) -> str:
    """A one-line rendering, e.g. 'negation(1.3*model, 0.3*stc_aoa)'."""
    if "op" in spec:
        inner = ", ".join(describe(t) for t in spec.get("terms", []))
        if spec["op"] == "negation":
            a0, a1 = spec.get("alpha0", 1.3), spec.get("alpha1", 0.3)
            terms = spec.get("terms", [{}, {}])
            return f"negation({a0:g}*{describe(terms[0])}, {a1:g}*{describe(terms[1])})"
        return f"{spec['op']}({inner})"
    w = spec.get("weight", 1.0)
    return spec.get("energy", "?") if w == 1 else f"{w:g}*{spec.get('energy', '?')}"


class _Builder:
    def __init__(self, model, problem: Problem | None, n: int, drag_model, guidance: float = 0.0) -> None:
        self.model, self.problem, self.n, self.guidance = model, problem, n, guidance
        self.drag_model = drag_model
        self.uses_drag = False
        # the model's leaves and the constraints' x_0 estimates share the conditioned eps they
        # compute at the same x within a step (one network pass fewer a step: SharedEps)
        self.shared = SharedEps()

    def node(self, spec: Any, where: str, second_of_negation: bool) -> Energy:
        if not isinstance(spec, dict):
            raise ComposeError(f"{where}: must be an object with 'op' or 'energy', got {type(spec).__name__}")
        if where.count(".terms[") > MAX_DEPTH:
            raise ComposeError(f"{where[:60]}...: nested more than {MAX_DEPTH} operators deep")
        if "op" in spec and "energy" in spec:
            raise ComposeError(f"{where}: has both 'op' and 'energy'; a node is one or the other")
        if "op" in spec:
            return self.op(spec, where)
        if "energy" in spec:
            return self.leaf(spec, where, second_of_negation)
        raise ComposeError(f"{where}: needs 'op' (one of {', '.join(OPS)}) or 'energy' (one of {', '.join(LEAVES)})")

    # --- inner nodes --------------------------------------------------------------------
    def op(self, spec: dict, where: str) -> Energy:
        op = spec["op"]
        if op not in OPS:
            raise ComposeError(f"{where}.op: {excerpt(op)} is not known (allowed: {', '.join(OPS)})")
        _check_keys(spec, _OP_KEYS[op], where)
        terms = spec.get("terms")
        if not isinstance(terms, list) or not terms:
            raise ComposeError(f"{where}.terms: must be a non-empty list of nodes")
        if op == "negation" and len(terms) != 2:
            raise ComposeError(f"{where}.terms: negation takes exactly 2 terms (E0 - E1), got {len(terms)}")
        energies = [self.node(t, f"{where}.terms[{i}]", second_of_negation=op == "negation" and i == 1)
                    for i, t in enumerate(terms)]
        if op == "negation":
            a0 = _number(spec, "alpha0", where, 1.3, minimum=0.0)
            a1 = _number(spec, "alpha1", where, 0.3, minimum=0.0)
            return Negation(energies[0], energies[1], a0, a1)
        weights = [_number(t, "weight", f"{where}.terms[{i}]", 1.0, minimum=0.0) for i, t in enumerate(terms)]
        if op == "product":
            return Product(energies, weights)
        if "weights" in spec:
            weights = spec["weights"]
            if (not isinstance(weights, list) or len(weights) != len(terms)
                    or not all(isinstance(w, (int, float)) and w > 0 for w in weights)):
                raise ComposeError(f"{where}.weights: must be {len(terms)} numbers > 0")
        temperature = spec.get("temperature", "sigma")
        if temperature not in ("sigma", 1, 1.0):
            raise ComposeError(f"{where}.temperature: must be 'sigma' (exact level mixture) or 1 (the paper's Eq. mix)")
        return Mixture(energies, weights, schedule=self.model.schedule if temperature == "sigma" else None)

    # --- leaves -------------------------------------------------------------------------
    def leaf(self, spec: dict, where: str, second_of_negation: bool) -> Energy:
        name = spec["energy"]
        if name not in LEAVES:
            raise ComposeError(f"{where}.energy: {excerpt(name)} is not known (allowed: {', '.join(LEAVES)})")
        _check_keys(spec, _COMMON | _LEAF_KEYS[name], where)
        if name == "model":
            return ModelEnergy(self.model, self.model.condition(self.problem, self.n), self.guidance, shared=self.shared)
        if name == "drag":
            return self.drag(spec, where)
        g = self.constraint(name, spec, where)
        satisfied = spec.get("satisfied", second_of_negation)
        if not isinstance(satisfied, bool):
            raise ComposeError(f"{where}.satisfied: must be true or false")
        lam = _number(spec, "lam", where, DEFAULT_LAM.get(name, 10.0), minimum=0.0)
        cap = spec.get("cap", DEFAULT_CAP)
        if cap != "none":
            cap = _number(spec, "cap", where, DEFAULT_CAP, minimum=0.0, strict=True)
        energy = ConstraintEnergy(g, self.model.scaler, lam=lam, negate=satisfied, cap=None if cap == "none" else cap)
        if self.model.scaler.vehicle is not None:  # states simulated from the thrust: read at the estimate
            # of the conditioned model, unguided: a guided eps extrapolates, and its estimate is no
            # trajectory (land --compose product:stc_aoa, 30 STC problems: 16 SCvx iterations
            # guided, 10 unguided; docs/journal.md, session 21)
            model = ModelEnergy(self.model, self.model.condition(self.problem, self.n), shared=self.shared)
            return OnEstimate(energy, model, self.model.scaler.clip_x0())
        return energy

    def drag(self, spec: dict, where: str) -> Energy:
        from .drag import drag_energy, load_drag_model

        self.uses_drag = True
        if "model" in spec:
            drag = load_drag_model(spec["model"], self.model)
        else:
            drag = self.drag_model or load_drag_model(None, self.model)
            self.drag_model = drag
        return drag_energy(drag, self.model, self.n)

    def constraint(self, name: str, spec: dict, where: str):
        p = self.problem
        if name == "stc_aoa":
            stc = p.stc_aoa if p is not None and p.stc_aoa is not None else None
            form = spec.get("form", "min")
            if form not in ("min", "cstc"):
                raise ComposeError(f"{where}.form: must be 'min' or 'cstc', got {excerpt(form)}")
            return stc_aoa(_number(spec, "V_alpha", where, stc.V_alpha if stc else 2.0, minimum=0.0, strict=True),
                           _number(spec, "alpha_max_deg", where, stc.alpha_max_deg if stc else 10.0, 0.0, True, 90.0),
                           form)
        if name == "thrust_bounds":
            return thrust_bounds(_number(spec, "T_min", where, p.T_min if p else None, minimum=0.0),
                                 _number(spec, "T_max", where, p.T_max if p else None, minimum=0.0, strict=True))
        if name == "gimbal":
            return gimbal(_number(spec, "delta_max_deg", where, p.delta_max_deg if p else None, 0.0, True, 90.0))
        if name == "glideslope":
            # the problem's own glide slope when it sets one (`--compose product:glideslope`)
            return glideslope(_number(spec, "gamma_deg", where, p.glideslope_deg if p else None, 0.0, True, 90.0))
        if name == "dynamics":
            return self.dynamics(spec, where)
        return max_time(_number(spec, "t_f_max", where, None, minimum=0.0, strict=True))


    def dynamics(self, spec: dict, where: str):
        from .dynamics import dynamics_defect

        substeps = spec.get("substeps", 2)
        if not is_int(substeps, 1, 20):
            raise ComposeError(f"{where}.substeps: must be an integer in [1, 20], got {excerpt(substeps)}")
        constants = self.problem if self.problem is not None else _PAPER_CONSTANTS
        return dynamics_defect(constants, _number(spec, "tol", where, 0.0, minimum=0.0), substeps)


# The vehicle constants of the paper (Problem's defaults), for unconditional dynamics energies.
_PAPER_CONSTANTS = type("PaperConstants", (), {name: Problem.__dataclass_fields__[name].default
                                               for name in ("g", "alpha_m", "r_T_B", "J_B")})


def _check_keys(spec: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise ComposeError(f"{where}: unknown field(s) {', '.join(map(str, unknown))[:120]} (allowed: {', '.join(sorted(allowed))})")


def _number(spec: dict, key: str, where: str, default: float | None, minimum: float | None = None,
            strict: bool = False, maximum: float | None = None) -> float:
    value = spec.get(key, default)
    if value is None:
        raise ComposeError(f"{where}.{key}: required (no problem to take it from)")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ComposeError(f"{where}.{key}: must be a finite number, got {excerpt(value)}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ComposeError(f"{where}.{key}: must be {'>' if strict else '>='} {minimum:g}, got {value:g}")
    if maximum is not None and value > maximum:
        raise ComposeError(f"{where}.{key}: must be <= {maximum:g}, got {value:g}")
    return float(value)
