"""Energy algebra of C-TrajDiffuser (paper Sec. "Compositional Diffusion").

Every object is an energy E(x, t) -> (N,) on the model's scaled image x (N, 18, K) -- rows
0..16 the trajectory, row 17 t_f (diffusion/representation.py) -- at 0-based diffusion steps
t (N,) long. The toy energies of the tests show that nothing here needs that shape: x may be
any (N, ...) tensor.

Convention (as diffusion/networks.py, where the networks are trained this way):

    eps(x, t) = grad_x E(x, t)                       the noise prediction,
    score_t(x) = -eps(x, t) / sigma_t,               sigma_t = sqrt(1 - alpha_bar_t),
    p_t(x) ∝ exp(-E(x, t) / sigma_t).

The paper writes eps = grad E / sigma_t with p_t ∝ exp(-E); the two differ only in where the
factor sigma_t sits, and this module keeps it out of E, as the trained EnergyModel does.

Compositions (paper Eqs. prod, mix, neg; Du et al. 2020, 2023):
    Product(terms, w)       sum_i w_i E_i                        p ∝ prod_i p_i^{w_i}
    Mixture(terms, w)       -T logsumexp_i(-E_i / T + log w_i)   p ∝ sum_i w_i p_i   (w normalized)
    Negation(e0, e1, a0, a1) a0 E0 - a1 E1                       p ∝ p_0^{a0} / p_1^{a1}
Product and Negation are linear, so their eps is the same combination of the terms' eps at
every level. The mixture is exact at temperature T = sigma_t (pass the schedule); with T = 1
(no schedule) it is the paper's Eq. mix taken literally. Composites compose further, and
`a + b` (Product of both) and `w * a` (Product with weight w) are shorthand.

ConstraintEnergy (paper Eqs. statetrigenergy, statetrigenergyneg) decodes x to physical units
and turns an inequality g(z, t_f) <= 0 into lam * sum relu(g)^2 (zero exactly where g holds),
or, with negate=True, into lam * sum relu(-g)^2 (the "satisfied amount", zero exactly where g
is violated) for use as E1 of a Negation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ..diffusion.representation import TrajectoryScaler
from ..diffusion.samplers import predict_x0
from ..diffusion.schedule import NoiseSchedule

ConstraintFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def level_sigma(schedule: NoiseSchedule, t: torch.Tensor) -> torch.Tensor:
    """sigma_t = sqrt(1 - alpha_bar_t) for 0-based steps t (N,): the level's temperature."""
    return schedule.sigma[t]


class Energy:
    """Base class: subclasses define `energy`; `eps` is its gradient through autograd."""

    def energy(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(N,) energies."""
        raise NotImplementedError

    def energy_and_eps(self, x: torch.Tensor, t: torch.Tensor,
                       weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """(w E (N,), grad_x sum w E) in one backward pass, both detached (no create_graph). The
        weight w enters before the backward pass, as it does when this energy is a term of a
        composite's graph: a term that caps its gradient (OnEstimate) caps the weighted one."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            e = self.energy(x, t) if weight == 1.0 else weight * self.energy(x, t)
            if not e.requires_grad:  # constant in x (a constraint with nothing to act on)
                return e.detach(), torch.zeros_like(x)
            (grad,) = torch.autograd.grad(e.sum(), x, allow_unused=True)
        return e.detach(), torch.zeros_like(x) if grad is None else grad

    def eps(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """grad_x E(x, t): the composed noise prediction (what the samplers consume)."""
        return self.energy_and_eps(x, t)[1]

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.energy(x, t)

    # --- shorthand ----------------------------------------------------------------------
    def __add__(self, other: Energy) -> Product:
        if not isinstance(other, Energy):
            return NotImplemented
        return Product([self, other])

    def __mul__(self, w: float) -> Product:
        if isinstance(w, Energy):
            return NotImplemented
        return Product([self], [float(w)])

    __rmul__ = __mul__


class ModelEnergy(Energy):
    """A trained TrajDiffuser's energy for a fixed condition, in this module's convention:
    E_theta(x, t, cond) / sigma_t, whose gradient is the network's eps (EnergyModel follows the
    paper, eps = grad E_theta / sigma_t).

    `cond` is (N, n_cond) or (1, n_cond) (broadcast over the batch; n_cond = model.config.n_cond),
    from model.condition(problem_or_None, n).
    `model` is a TrajDiffuser (its .net is used) or a bare EnergyModel.
    `guidance` w: the classifier-free guided energy (1 + w) E(x, t, c) - w E(x, t, 0)
    (EnergyModel.energy; rows with c = 0 unchanged), itself an energy, so it composes as any.
    `view`: a differentiable map from the composed image to this model's own (a model trained
    in another scaled space: compose/drag.py); None, the same image.
    `shared`: a SharedEps where this energy leaves the unguided conditioned eps it computes, and
    where, unguided, it looks for one first (compose/spec.py gives one to all of a build's leaves).
    """

    def __init__(self, model, cond: torch.Tensor, guidance: float = 0.0,
                 view: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 shared: SharedEps | None = None) -> None:
        self.net = getattr(model, "net", model)
        self.cond = cond
        self.guidance = float(guidance)
        self.view = view
        self.shared = shared

    @classmethod
    def for_problem(cls, model, problem, n: int, guidance: float = 0.0) -> ModelEnergy:
        return cls(model, model.condition(problem, n), guidance)

    def x0_estimate(self, x: torch.Tensor, t: torch.Tensor,
                    clip: Callable[[torch.Tensor], torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_0 estimate, clamped by `clip`; alpha_bar_t (N,)) from this energy's noise prediction
        at x, detached (the estimate is read, not differentiated through)."""
        alpha_bar = 1 - self.net.sigma.to(x)[t] ** 2
        return predict_x0(x, self.eps(x, t), alpha_bar.view(-1, *([1] * (x.dim() - 1))), clip), alpha_bar

    def _cond(self, x: torch.Tensor) -> torch.Tensor:
        cond = self.cond.to(dtype=x.dtype, device=x.device)
        return cond.expand(x.shape[0], -1) if cond.shape[0] == 1 and x.shape[0] != 1 else cond

    def energy(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        cond = self._cond(x)
        if self.view is not None:
            x = self.view(x)
        return self.net.energy(x, t, cond, self.guidance) / self.net.sigma.to(x)[t]

    def energy_and_eps(self, x: torch.Tensor, t: torch.Tensor,
                       weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        cond = self._cond(x)
        if self.shared is None or self.view is not None:
            return super().energy_and_eps(x, t, weight)
        if self.net.guided(self.guidance, cond):
            e, eps, eps_unguided = self.net.guided_eps_and_conditioned(x.detach(), t, cond, self.guidance)
            e = e / self.net.sigma.to(x)[t]
        else:
            e, eps = super().energy_and_eps(x, t)
            eps_unguided = eps
        self.shared.put(self.net, x, t, cond, eps_unguided)
        return (e, eps) if weight == 1.0 else (weight * e, weight * eps)  # nothing here caps a gradient

    def eps(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        if self.shared is not None and self.view is None:
            cond = self._cond(x)
            if not self.net.guided(self.guidance, cond):
                hit = self.shared.get(self.net, x, t, cond)
                if hit is not None:
                    return hit
        return self.energy_and_eps(x, t)[1]


class SharedEps:
    """The unguided conditioned eps that a ModelEnergy computed last (guided: the conditioned
    half of its pass), keyed by its network and (x, t, cond), for an unguided ModelEnergy of the
    same network and condition to reuse: the product of a model whose states are simulated and
    a constraint read at its x_0 estimate (OnEstimate) evaluates both at every step, and the
    guided pass already holds the unguided half. A hit needs the same network and equal values
    (not the same tensor objects), so a stale entry is never read."""

    def __init__(self) -> None:
        self._entry: tuple[int, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def put(self, net, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, eps: torch.Tensor) -> None:
        self._entry = (id(net), x.detach().clone(), t.clone(), cond.detach().clone(), eps.detach().clone())

    def get(self, net, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor | None:
        if self._entry is None:
            return None
        key, ex, et, ec, eps = self._entry
        same = (key == id(net) and ex.shape == x.shape and et.shape == t.shape and ec.shape == cond.shape
                and torch.equal(ex, x.detach()) and torch.equal(et, t) and torch.equal(ec, cond.detach()))
        return eps.clone() if same else None


def _weights(weights: Sequence[float] | None, n: int, what: str) -> torch.Tensor:
    if n == 0:
        raise ValueError(f"{what} needs at least one term")
    w = torch.ones(n, dtype=torch.float64) if weights is None else torch.as_tensor(weights, dtype=torch.float64)
    if w.shape != (n,):
        raise ValueError(f"{what}: {n} terms but weights of shape {tuple(w.shape)}")
    return w


class Product(Energy):
    """sum_i w_i E_i(x, t): the product of the terms' densities (paper Eq. prod)."""

    def __init__(self, terms: Sequence[Energy], weights: Sequence[float] | None = None) -> None:
        self.terms = list(terms)
        self.weights = _weights(weights, len(self.terms), "Product")

    def energy(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return sum(float(w) * e.energy(x, t) for w, e in zip(self.weights, self.terms, strict=True))

    def energy_and_eps(self, x: torch.Tensor, t: torch.Tensor,
                       weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        return _linear(self.terms, [weight * float(w) for w in self.weights], x, t)


class Mixture(Energy):
    """-T logsumexp_i(-E_i / T + log w_i), weights normalized to sum 1 (paper Eq. mix).

    T = 1 without a schedule (the paper's equation as written); with a schedule T = sigma_t,
    which makes exp(-E / sigma_t) exactly sum_i w_i exp(-E_i / sigma_t), the mixture of the
    terms' level densities in this module's convention.
    """

    def __init__(self, terms: Sequence[Energy], weights: Sequence[float] | None = None,
                 schedule: NoiseSchedule | None = None) -> None:
        self.terms = list(terms)
        w = _weights(weights, len(self.terms), "Mixture")
        if torch.any(w <= 0):
            raise ValueError("Mixture weights must be > 0")
        self.log_weights = torch.log(w / w.sum())
        self.schedule = schedule

    def energy(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        e = torch.stack([term.energy(x, t) for term in self.terms], dim=1)  # (N, terms)
        temp = torch.ones_like(e[:, :1]) if self.schedule is None else level_sigma(self.schedule, t).to(e)[:, None]
        return -temp[:, 0] * torch.logsumexp(-e / temp + self.log_weights.to(e), dim=1)


class Negation(Energy):
    """alpha0 E0 - alpha1 E1: p_0^{alpha0} / p_1^{alpha1} (paper Eq. neg; the paper's 1.3, 0.3)."""

    def __init__(self, e0: Energy, e1: Energy, alpha0: float = 1.3, alpha1: float = 0.3) -> None:
        self.e0, self.e1 = e0, e1
        self.alpha0, self.alpha1 = float(alpha0), float(alpha1)

    def energy(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.alpha0 * self.e0.energy(x, t) - self.alpha1 * self.e1.energy(x, t)

    def energy_and_eps(self, x: torch.Tensor, t: torch.Tensor,
                       weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        return _linear([self.e0, self.e1], [weight * self.alpha0, -weight * self.alpha1], x, t)


def _linear(terms: Sequence[Energy], weights: Sequence[float], x: torch.Tensor,
            t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A linear composite's (E, eps): the sum of its terms' own, each weighted before its backward
    pass (Energy.energy_and_eps). The model's leaves go first, so that a constraint read at its
    x_0 estimate finds the eps they computed (SharedEps)."""
    order = sorted(range(len(terms)), key=lambda i: not isinstance(terms[i], ModelEnergy))
    parts = {i: terms[i].energy_and_eps(x, t, weights[i]) for i in order}
    return sum(parts[i][0] for i in range(len(terms))), sum(parts[i][1] for i in range(len(terms)))


# OnEstimate: the largest root-mean-square of its gradient per sample, in units of the noise
# (the model's eps has RMS ~1). Through the simulation of the thrust the constraint's gradient
# reached 1e3 and more, and its steps threw samples off (a candidate simulated-states model,
# seed 20261315, 100 samples: the product by reverse DDIM and by MALA diverged, the negation
# left 7.2 %); capped at 0.3 the product left 0.0 % by reverse and 0.25 % by MALA, the negation
# 0.0 % (at 1: 2.85 / 5.0 / 0.3 %; docs/journal.md, session 22).
ESTIMATE_GRADIENT_CAP = 0.3


class _CapGradient(torch.autograd.Function):
    """The identity, whose backward scales each sample's gradient down to an RMS of at most `cap`."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, cap: float) -> torch.Tensor:
        ctx.cap = cap
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        rms = grad.flatten(1).pow(2).mean(dim=1).sqrt().clamp(min=torch.finfo(grad.dtype).tiny)
        scale = (ctx.cap / rms).clamp(max=1.0).view(-1, *([1] * (grad.dim() - 1)))
        return grad * scale, None


class OnEstimate(Energy):
    """alpha_bar_t * E(x_0(x_t), t): an energy of the trajectory read at a model's x_0 estimate
    of x_t (ModelEnergy.x0_estimate, clamped by `clip`) instead of at x_t, as diffusion
    posterior sampling reads a measurement (Chung et al. 2023); its gradient is
    sqrt(alpha_bar_t) grad E at the estimate, each sample's capped at an RMS of `cap` (None: no
    cap; ESTIMATE_GRADIENT_CAP). For a model whose states are the simulation of
    its thrust (representation.py): decoding a noisy x_t simulates the noise, whose effect
    grows along the trajectory (the product with the STC left 12.7 % of nodes violating, with
    samples whose simulation diverged; docs/journal.md, session 21), while the estimate
    decodes to a trajectory. The weight fades the term out where the estimate is a blur. The
    cap bounds each step's push as a trust region does; the energy itself is not changed, so
    MALA's and HMC's tests still target it (the proposal takes the capped gradient, and the
    test uses that proposal's density)."""

    def __init__(self, term: Energy, model: ModelEnergy, clip: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 cap: float | None = ESTIMATE_GRADIENT_CAP) -> None:
        if cap is not None and not cap > 0:
            raise ValueError(f"OnEstimate cap must be > 0 or None, got {cap}")
        self.term, self.model, self.clip, self.cap = term, model, clip, cap

    def energy(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        if self.cap is not None and x.requires_grad:
            x = _CapGradient.apply(x, self.cap)
        x0, alpha_bar = self.model.x0_estimate(x, t, self.clip)
        return alpha_bar.to(x) * self.term.energy(x0, t)


class ConstraintEnergy(Energy):
    """lam * sum_j relu(g_j(z, t_f))^2 (paper Eq. statetrigenergy), or with negate=True
    lam * sum_j relu(-g_j)^2, the squared satisfied amount (Eq. statetrigenergyneg).

    g maps physical z (N, 17, K) and t_f (N,) to (N, M) values, <= 0 where satisfied
    (compose/constraints.py). x is decoded differentiably: z = x * scale + center, t_f = the
    mean of row 17. The energy does not depend on the diffusion step t: it is evaluated on
    the noisy x_t, as in the paper.
    """

    def __init__(self, g: ConstraintFn, scaler: TrajectoryScaler, lam: float = 10.0, negate: bool = False,
                 cap: float | None = None) -> None:
        self.g = g
        self.lam = float(lam)
        self.negate = bool(negate)
        self.cap = None if cap is None else float(cap)  # negate: count the satisfied amount up to cap only
        self.scaler = scaler

    def decode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scaled images (N, 18, K) -> physical z (N, 17, K) and t_f (N,), keeping the graph."""
        return self.scaler.decode_differentiable(x)

    def violation(self, x: torch.Tensor) -> torch.Tensor:
        """g at the decoded x: (N, M), > 0 where violated."""
        z, t_f = self.decode(x)
        g = self.g(z, t_f)
        if g.dim() != 2 or g.shape[0] != x.shape[0]:
            raise ValueError(f"constraint must return (N, M) = ({x.shape[0]}, M), got {tuple(g.shape)}")
        return g

    def violated(self, x: torch.Tensor) -> torch.Tensor:
        """(N, M) bool: which entries violate the constraint."""
        return self.violation(x) > 0

    def energy(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        g = self.violation(x)
        part = torch.relu(-g) if self.negate else torch.relu(g)
        if self.negate and self.cap is not None:
            part = part.clamp(max=self.cap)
        return self.lam * part.pow(2).sum(dim=1)
