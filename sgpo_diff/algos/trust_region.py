"""Trust-region tools on a module's parameters as one vector, shared by TRPO and CPO: flat parameters and gradients,
Fisher-vector products by double backward of the mean KL (+ damping), conjugate gradient for H^-1 g, and a
bounded backtracking line search.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def flat_params(module: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.data.reshape(-1) for p in module.parameters()])


def set_flat_params(module: torch.nn.Module, flat: torch.Tensor) -> None:
    i = 0
    for p in module.parameters():
        n = p.numel()
        p.data.copy_(flat[i : i + n].view_as(p))
        i += n


def flat_grad(y: torch.Tensor, module: torch.nn.Module, **kw) -> torch.Tensor:
    grads = torch.autograd.grad(y, list(module.parameters()), **kw)
    return torch.cat([g.reshape(-1) for g in grads])


def fisher_vector_product(kl_fn: Callable[[], torch.Tensor], module: torch.nn.Module, damping: float
                          ) -> Callable[[torch.Tensor], torch.Tensor]:
    """v -> (H + damping I) v with H = d^2 mean-KL / d theta^2 at the current parameters, by double backward.

    ``kl_fn()`` must return the mean KL(pi_k || pi_theta) whose value and gradient are 0 at theta = theta_k.
    """
    kl = kl_fn()
    grad_kl = flat_grad(kl, module, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        hv = torch.autograd.grad(grad_kl @ v, list(module.parameters()), retain_graph=True)
        return torch.cat([h.reshape(-1) for h in hv]) + damping * v

    return fvp


def conjugate_gradient(Av: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int = 10,
                       tol: float = 1e-10) -> torch.Tensor:
    """Approximately solve A x = b for symmetric positive definite A given only products A v."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr < tol:
            break
        Ap = Av(p)
        alpha = rr / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def line_search(
    module: torch.nn.Module,
    theta0: torch.Tensor,
    step: torch.Tensor,
    accept: Callable[[], tuple[bool, dict]],
    backtrack_coef: float = 0.8,
    max_backtracks: int = 15,
) -> tuple[int, dict]:
    """Try theta0 + coef^j step for j = 0..max_backtracks-1; keep the first one ``accept()`` approves.

    Returns (j, stats of the accepted candidate); j = -1 and theta0 restored when none is accepted.
    """
    stats: dict = {}
    for j in range(max_backtracks):
        set_flat_params(module, theta0 + backtrack_coef**j * step)
        ok, stats = accept()
        if ok:
            return j, stats
    set_flat_params(module, theta0)
    return -1, stats
