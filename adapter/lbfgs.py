"""A batched L-BFGS: B independent problems minimised at once, each with its own memory, step
and line search (no two problems share a step). The quasi-Newton method of S2DHand's
rotation-guided refinement (adapter.s2dhand.rotation_refine), written for objectives that are
separable over the batch: row i of the value depends on row i of x only."""

from __future__ import annotations

from collections.abc import Callable

import torch

Objective = Callable[[torch.Tensor], torch.Tensor]  # x (B, n) -> f (B,), differentiable by autograd


def value_and_grad(objective: Objective, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """f = objective(x) (B,) and its exact gradient (B, n) by autograd, both detached."""
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        f = objective(x)
        (g,) = torch.autograd.grad(f.sum(), x)  # separable: the sum's gradient is each row's
    return f.detach(), g


def lbfgs_minimise(objective: Objective, x0: torch.Tensor, iters: int, ftol: float = 0.0, history: int = 10,
                   max_step: float = float("inf"), eligible: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Minimise objective(x) per row of x, from x0 (B, n) float64, `iters` iterations at most.

    Per problem: the two-loop recursion over its last `history` curvature pairs (a pair whose
    s.y is not clearly positive is stored as a no-op for that problem), H0 = gamma I with
    gamma = s.y / y.y of its last accepted pair; before the first such pair the step along -g
    is 2 f / |g|^2, which zeroes the linearised residual sqrt(f) (the objective is taken to be
    >= 0 with minimum 0, a squared residual). A direction that is not a descent falls back to
    that gradient step; no step is longer than `max_step` (a trust cap, default none); Armijo
    backtracking (c1 = 1e-4, halving, 20 trials at most) that also demands a strict decrease.

    A problem is optimised only where `eligible` (B,) bool (default all), its start has
    f > ftol and f and the gradient are finite; it stops at f <= ftol, or when no step was
    accepted or a value turned non-finite. Returns (x_best (B, n), f_best (B,), f_start (B,)):
    the best point seen per problem, so f_best <= f_start (a problem that could not improve
    comes back at x0)."""
    batch = x0.shape[0]
    x = x0.clone()
    f, g = value_and_grad(objective, x)
    best_x, best_f, f_start = x.clone(), f.clone(), f.clone()
    active = (f > ftol) & torch.isfinite(f) & torch.isfinite(g).all(-1)
    if eligible is not None:
        active = active & eligible
    mem_s: list[torch.Tensor] = []
    mem_y: list[torch.Tensor] = []
    mem_rho: list[torch.Tensor] = []
    gamma = torch.zeros(batch, dtype=torch.float64)  # H0 = gamma I; 0 until a curvature pair exists
    for _ in range(iters):
        if not bool(active.any()):
            break
        # Two-loop recursion, per problem; a rejected curvature pair is stored with rho = 0,
        # which makes it a no-op for that problem.
        d = -g
        alphas = []
        for s_k, y_k, rho_k in zip(reversed(mem_s), reversed(mem_y), reversed(mem_rho)):
            alpha = rho_k * (s_k * d).sum(-1)
            d = d - alpha[:, None] * y_k
            alphas.append(alpha)
        gg = (g * g).sum(-1)
        # No curvature yet: the step along -g that zeroes the linearised residual sqrt(f),
        # 2 f / |g|^2 (the trust cap below bounds it).
        first = 2.0 * f / gg.clamp(min=1e-300)
        d = d * torch.where(gamma > 0, gamma, first)[:, None]
        for s_k, y_k, rho_k, alpha in zip(mem_s, mem_y, mem_rho, reversed(alphas)):
            beta = rho_k * (y_k * d).sum(-1)
            d = d + (alpha - beta)[:, None] * s_k
        slope = (g * d).sum(-1)
        bad = ~(slope < 0) | ~torch.isfinite(slope)
        d = torch.where(bad[:, None], -first[:, None] * g, d)
        # The trust cap (ordinary steps are far shorter; it only tames near-degenerate problems).
        length = d.norm(dim=-1, keepdim=True)
        d = d * torch.clamp(max_step / length.clamp(min=1e-300), max=1.0)
        slope = (g * d).sum(-1)
        d = torch.where(active[:, None], d, torch.zeros_like(d))
        # Armijo backtracking, per problem.
        t = torch.ones(batch, dtype=torch.float64)
        accepted = torch.zeros(batch, dtype=torch.bool)
        x_new = x.clone()
        with torch.no_grad():
            for _ls in range(20):
                trial = x + t[:, None] * d
                f_trial = objective(trial)
                ok = active & ~accepted & torch.isfinite(f_trial) & (f_trial <= f + 1e-4 * t * slope) & (f_trial < f)
                x_new = torch.where(ok[:, None], trial, x_new)
                accepted |= ok
                if bool((accepted | ~active).all()):
                    break
                t = torch.where(accepted, t, 0.5 * t)
        f_new, g_new = value_and_grad(objective, x_new)
        s_k, y_k = x_new - x, g_new - g
        sy = (s_k * y_k).sum(-1)
        yy = (y_k * y_k).sum(-1)
        curv = accepted & (sy > 1e-12 * (s_k * s_k).sum(-1).sqrt() * yy.sqrt()) & torch.isfinite(g_new).all(-1)
        mem_s.append(torch.where(curv[:, None], s_k, torch.zeros_like(s_k)))
        mem_y.append(torch.where(curv[:, None], y_k, torch.zeros_like(y_k)))
        mem_rho.append(torch.where(curv, 1.0 / torch.where(curv, sy, torch.ones_like(sy)), torch.zeros_like(sy)))
        if len(mem_s) > history:
            mem_s.pop(0), mem_y.pop(0), mem_rho.pop(0)
        gamma = torch.where(curv, sy / yy.clamp(min=1e-300), gamma)
        finite = torch.isfinite(f_new) & torch.isfinite(g_new).all(-1)
        keep = accepted & finite
        x = torch.where(keep[:, None], x_new, x)
        f = torch.where(keep, f_new, f)
        g = torch.where(keep[:, None], g_new, g)
        better = keep & (f < best_f)
        best_x = torch.where(better[:, None], x, best_x)
        best_f = torch.where(better, f, best_f)
        active = active & keep & (f > ftol)
    return best_x, best_f, f_start
