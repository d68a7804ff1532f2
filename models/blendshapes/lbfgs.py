"""Batched L-BFGS: many independent small problems solved at once, each with its own
curvature history and its own backtracking (Armijo) line search.

torch.optim.LBFGS treats a batch as one problem with one step length, which
converges badly when the faces of a batch are independent and differently
scaled; here everything is a (B, D) tensor and every face steps on its own.
"""
from __future__ import annotations

from typing import Callable

import torch


def lbfgs_batched(f: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor], z0: torch.Tensor, iters: int = 100,
                  history: int = 10, max_backtrack: int = 10, c1: float = 1e-4, tol: float = 1e-10) -> torch.Tensor:
    """Minimize ``f(z, idx) -> (len(z),)`` (per-problem objectives of the problems ``idx``, all when
    None) from ``z0`` (B, D); returns z (B, D). Backtracking re-evaluates only the problems whose
    trial step was not yet accepted."""
    z = z0.detach().clone()
    b, d = z.shape

    def value_grad(z):
        z = z.detach().requires_grad_(True)
        v = f(z, None)
        (g,) = torch.autograd.grad(v.sum(), z)
        return v.detach(), g.detach()

    v, g = value_grad(z)
    s_hist = torch.zeros(b, history, d)
    y_hist = torch.zeros(b, history, d)
    rho = torch.zeros(b, history)
    n_hist = 0
    active = torch.ones(b, dtype=torch.bool)
    for _ in range(iters):
        # two-loop recursion over the stored pairs, newest first
        q = g.clone()
        k = min(n_hist, history)
        alphas = []
        for i in range(k):
            j = (n_hist - 1 - i) % history
            a = rho[:, j] * (s_hist[:, j] * q).sum(1)
            q = q - a[:, None] * y_hist[:, j]
            alphas.append((j, a))
        if k:
            j = (n_hist - 1) % history
            yy = (y_hist[:, j] * y_hist[:, j]).sum(1)
            gamma = torch.where(yy > 0, (s_hist[:, j] * y_hist[:, j]).sum(1) / yy.clamp_min(1e-30), torch.ones(b))
            q = q * gamma[:, None]
        # no curvature pair yet (start, or after a restart): unit-length steepest-descent step
        fresh = rho.abs().sum(1) == 0
        q[fresh] = g[fresh] / g[fresh].norm(dim=1, keepdim=True).clamp_min(1e-12)
        for j, a in reversed(alphas):
            bb = rho[:, j] * (y_hist[:, j] * q).sum(1)
            q = q + (a - bb)[:, None] * s_hist[:, j]
        direction = -q
        slope = (direction * g).sum(1)
        bad = slope >= 0                                    # not a descent direction: fall back to -g
        direction[bad] = -g[bad]
        slope = torch.where(bad, -(g * g).sum(1), slope)

        step = torch.ones(b)
        accepted = ~active
        z_new, v_new = z.clone(), v.clone()
        for _ in range(max_backtrack):
            idx = (~accepted).nonzero().squeeze(1)
            trial = z[idx] + step[idx, None] * direction[idx]
            with torch.no_grad():
                vt = f(trial, idx)
            ok = torch.isfinite(vt) & (vt <= v[idx] + c1 * step[idx] * slope[idx])
            z_new[idx[ok]], v_new[idx[ok]] = trial[ok], vt[ok]
            accepted[idx[ok]] = True
            if accepted.all():
                break
            step = torch.where(accepted, step, step * 0.5)
        moved = accepted & active
        # a failed line search drops that problem's curvature history (restart from steepest
        # descent); it stops only when a steepest-descent step fails too
        failed = active & ~moved
        fresh = rho.abs().sum(1) == 0
        restart = failed & ~fresh
        rho[restart] = 0.0
        s_hist[restart], y_hist[restart] = 0.0, 0.0
        if not (moved | restart).any():
            break
        _, g_new = value_grad(z_new)
        s, y = z_new - z, g_new - g
        sy = (s * y).sum(1)
        keep = moved & (sy > 1e-12)
        j = n_hist % history
        s_hist[keep, j], y_hist[keep, j] = s[keep], y[keep]
        rho[keep, j] = 1.0 / sy[keep]
        # problems that did not store a pair this round keep a zero pair (rho = 0: ignored)
        s_hist[~keep, j], y_hist[~keep, j], rho[~keep, j] = 0.0, 0.0, 0.0
        n_hist += 1
        converged = (v - v_new).abs() <= tol * (1 + v.abs())
        active = active & (moved & ~converged | restart)
        z, v, g = z_new, v_new, torch.where(moved[:, None], g_new, g)
        if not active.any():
            break
    return z
