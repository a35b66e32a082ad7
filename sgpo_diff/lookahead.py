"""Look-ahead cost networks of SGPO (eq. 7) and their L1 training (eq. 12).

For every horizon i in M (default {1, 6, 11, 16, 21}) the networks predict the change of the step cost i steps
ahead, linearised in the action taken now:

    c_step(s_{t+i}) - c_step(s_t)  ~=  g_i(s_t)^T a_t + b_i(s_t),      g_i(s) in R^m, b_i(s) in R      (eq. 7)

and are fitted on the epoch's transitions by the L1 loss

    L = sum_i E | g_i(s_t)^T a_t + b_i(s_t) + c_step(s_t) - c_step(s_{t+i}) |                          (eq. 12)

``a_t`` is the action the environment actually executed (the safeguard's a*, not the sampled a): the networks
model the environment under the executed actions, which is what the safeguard constrains next time.

Each horizon has its own parameters (theta_g^i, theta_b^i in the paper), evaluated together as one batched
ensemble. The output layer starts at zero, so before any data ``g = b = 0`` and the safeguard's rows read
``0 . a* <= d_step - c_step(s)``: satisfied where the state is already safe, an infeasible zero row (dropped by
the prefix rule) where it is not. An untrained safeguard therefore never changes an action.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

__all__ = ["ACTIVATIONS", "LookaheadModel", "LookaheadNet", "fit_lookahead", "held_actions", "lookahead_loss",
           "lookahead_targets"]


@runtime_checkable
class LookaheadModel(Protocol):
    """What the safeguard needs of a look-ahead model: g_i(s), b_i(s) of eq. 7 for every horizon i in ``horizons``
    (nearest first), for a batch of normalised observations, in torch (``model(obs)``, the differentiable guide
    loss) and in numpy (``forward_numpy``, the rollout). :class:`LookaheadNet` learns them (eq. 12);
    ``sgpo_diff.oracle.OracleLookahead`` measures them on the simulator."""

    horizons: tuple[int, ...]

    def __call__(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, n) -> g (B, K, m), b (B, K)."""
        ...

    def forward_numpy(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same in numpy."""
        ...


# hidden-layer activations: (torch, numpy) versions. relu fits several times faster on CPUs where torch.tanh is slow
ACTIVATIONS = {"tanh": (torch.tanh, lambda x: np.tanh(x, out=x)), "relu": (torch.relu, lambda x: np.maximum(x, 0.0, out=x))}


class _EnsembleLinear(nn.Module):
    """K independent linear layers applied at once: (K, B, n_in) -> (K, B, n_out)."""

    def __init__(self, k: int, n_in: int, n_out: int, zero: bool = False) -> None:
        super().__init__()
        bound = 1.0 / np.sqrt(n_in)
        self.weight = nn.Parameter(torch.empty(k, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(k, 1, n_out).uniform_(-bound, bound))
        if zero:
            nn.init.zeros_(self.weight)
            nn.init.zeros_(self.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class LookaheadNet(nn.Module):
    """g_i(s), b_i(s) for every horizon i (eq. 7), one MLP per horizon evaluated as a batched ensemble."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        horizons: Sequence[int] = (1, 6, 11, 16, 21),
        hidden: Sequence[int] = (64, 64),
        activation: str = "relu",
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose one of {tuple(ACTIVATIONS)}")
        self.activation = activation
        self._act, self._act_np = ACTIVATIONS[activation]
        horizons = tuple(int(i) for i in horizons)
        if not horizons or any(i < 1 for i in horizons) or list(horizons) != sorted(set(horizons)):
            raise ValueError(f"horizons must be increasing integers >= 1 (nearest first), got {horizons}")
        self.horizons, self.obs_dim, self.act_dim = horizons, obs_dim, act_dim
        K, sizes = len(horizons), [obs_dim, *hidden]
        self.hidden = nn.ModuleList(_EnsembleLinear(K, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.out = _EnsembleLinear(K, sizes[-1], act_dim + 1, zero=True)  # untrained: g = b = 0

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, n) -> g (B, K, m), b (B, K)."""
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs has shape {tuple(obs.shape)}; expected (B, {self.obs_dim})")
        first, *rest = self.hidden
        K, h = first.weight.shape[0], first.weight.shape[2]
        # the K first layers share their input: one (B, n) x (n, K h) product, then (K, B, h) for the rest
        w = first.weight.permute(1, 0, 2).reshape(self.obs_dim, K * h)
        x = self._act(torch.addmm(first.bias.reshape(K * h), obs, w)).reshape(-1, K, h).transpose(0, 1)
        for layer in rest:
            x = self._act(layer(x))
        out = self.out(x).permute(1, 0, 2)  # (B, K, m + 1)
        return out[..., : self.act_dim], out[..., self.act_dim]

    def forward_numpy(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same as :meth:`forward` in numpy, without torch's per-op overhead: the rollout path.

        Uses numpy views of the parameters (they follow in-place updates by the optimiser or ``load_state_dict``;
        rebuilt if the parameters are replaced, e.g. by ``.to(dtype)``).
        """
        first = self.hidden[0]
        if getattr(self, "_np_key", None) != first.weight.data_ptr():
            layers = [*self.hidden, self.out]
            self._np_layers = [(lay.weight.detach().numpy(), lay.bias.detach().numpy()) for lay in layers]
            self._np_key = first.weight.data_ptr()
        (w, b), *rest = self._np_layers
        act = self._act_np  # in place, like the bias additions: fewer temporaries per rollout step
        x = np.matmul(np.asarray(obs)[None], w)  # (K, B, h): every horizon's first layer at once
        x += b
        for w, b in rest[:-1]:
            x = act(x) @ w
            x += b
        w, b = rest[-1]
        out = act(x) @ w
        out += b
        out = out.transpose(1, 0, 2)
        return out[..., : self.act_dim], out[..., self.act_dim]

    def predict(self, obs: torch.Tensor, act: torch.Tensor, fixed_g: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted c_step(s_{t+i}) - c_step(s_t) for every horizon: (B, K) = g . a + b; ``act`` is (B, m), one
        action for every horizon, or (B, K, m), one per horizon (the held actions of :func:`held_actions`).
        ``fixed_g`` (B,) bool: on those samples g enters without a gradient (only b learns from them)."""
        g, b = self(obs)
        if fixed_g is not None:
            g = torch.where(fixed_g[:, None, None], g.detach(), g)
        return (g * (act if act.ndim == 3 else act[:, None, :])).sum(-1) + b


def lookahead_targets(
    c_step: np.ndarray,
    c_step_next: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    horizons: Sequence[int],
) -> tuple[np.ndarray, np.ndarray]:
    """Targets c_step(s_{t+i}) - c_step(s_t) of eq. 12 and where they are defined.

    Inputs are (T, N) arrays over T steps of N environments: ``c_step[t]`` of the state s_t the action was
    taken in, ``c_step_next[t]`` of the state reached (the final state when the episode ended there), and the
    episode-end flags of step t. Returns ``(targets, valid)`` of shape (T, N, K).

    Windows that cross an episode end: after a *truncation* the future is unknown, so the window is dropped
    (valid = False); after a *termination* the terminal state is absorbing, so c_step stays at its terminal
    value (a crash stays a crash). Windows that run past the end of the batch are dropped.
    """
    c_step, c_step_next = np.asarray(c_step, np.float64), np.asarray(c_step_next, np.float64)
    terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
    T, N = c_step.shape
    for name, x in (("c_step_next", c_step_next), ("terminated", terminated), ("truncated", truncated)):
        if x.shape != (T, N):
            raise ValueError(f"{name} has shape {x.shape}; expected (T, N) = {(T, N)} like c_step")
    def ahead(x: np.ndarray, j: int, fill) -> np.ndarray:  # row t holds x[t + j] (fill past the batch)
        out = np.full_like(x, fill)
        out[: T - j] = x[j:]
        return out

    targets = np.zeros((T, N, len(horizons)))
    valid = np.zeros((T, N, len(horizons)), dtype=bool)
    for k, i in enumerate(horizons):
        value, ok = np.zeros((T, N)), np.zeros((T, N), dtype=bool)
        open_ = np.ones((T, N), dtype=bool)  # no episode end and no batch end yet within the window
        for j in range(i):  # transition t + j reaches s_{t+j+1}
            inside = ahead(np.ones((T, N), dtype=bool), j, False)
            reached = ahead(c_step_next, j, np.nan)
            if j == i - 1:  # s_{t+i} itself was observed
                last = open_ & inside
                value, ok = np.where(last, reached, value), ok | last
                break
            end_term, end_trunc = ahead(terminated, j, False), ahead(truncated, j, False)
            absorbed = open_ & inside & end_term  # terminal state: c_step stays at its final value
            value, ok = np.where(absorbed, reached, value), ok | absorbed
            open_ &= inside & ~end_term & ~end_trunc  # a truncation (or the batch end) drops the window
        targets[..., k] = np.where(ok, value - c_step, 0.0)
        valid[..., k] = ok
    return targets, valid


def held_actions(act: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, horizons: Sequence[int],
                 hold: int) -> np.ndarray:
    """The action each horizon's row is fitted on when the safeguard plans to hold its action (``lookahead_hold``).

    With ``hold`` = 1 the row of horizon i is eq. 7 as written, the action a_t alone. With ``hold`` = H > 1 the row
    of horizon i models the action held for j = min(i, H) steps: it is fitted on the mean of the executed actions
    a_t, ..., a_{t+j-1} (up to the episode's end, where the window's target stops moving or is dropped), so g_i is
    the effect of keeping an action for j steps, which the safeguard's a* then stands for. ``act`` is (T, N, m)
    and the flags (T, N); returns (T, N, K, m). A window past the batch end averages the steps it has (its target
    is invalid anyway)."""
    act = np.asarray(act, np.float64)
    ended = np.asarray(terminated, bool) | np.asarray(truncated, bool)
    T = act.shape[0]
    out = np.empty((*act.shape[:2], len(horizons), act.shape[2]))
    total, count = np.zeros_like(act), np.zeros(act.shape[:2])
    open_ = np.ones(act.shape[:2], dtype=bool)  # no episode end yet within the window
    done = 0
    for k, i in sorted(enumerate(horizons), key=lambda x: x[1]):
        for j in range(done, min(i, hold)):  # add a_{t+j} where the window is still in the episode and the batch
            inside = open_[: T - j]
            total[: T - j] += np.where(inside[..., None], act[j:], 0.0)
            count[: T - j] += inside
            inside &= ~ended[j:]  # a view: the windows that end at t + j take no later action
            done = j + 1
        out[:, :, k] = total / np.maximum(count, 1)[..., None]
    return out


def lookahead_loss(
    net: LookaheadNet, obs: torch.Tensor, act: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor,
    fixed_g: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The L1 loss of eq. 12 (summed over horizons) and the mean absolute error per horizon (K,); ``fixed_g``: see
    :meth:`LookaheadNet.predict`."""
    err = (net.predict(obs, act, fixed_g) - targets).abs() * valid
    per_horizon = err.sum(0) / valid.sum(0).clamp(min=1)
    return per_horizon.sum(), per_horizon


def fit_lookahead(
    net: LookaheadNet,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    act: torch.Tensor,
    targets: torch.Tensor,
    valid: torch.Tensor,
    iters: int = 200,
    batch_size: int = 1024,
    holdout: float = 0.1,
    generator: torch.Generator | None = None,
    fixed_g: torch.Tensor | None = None,
) -> dict[str, np.ndarray]:
    """Fit the networks on one epoch's data by minibatch Adam steps on eq. 12.

    A random ``holdout`` fraction of the samples is kept out of training; returns the mean absolute error per
    horizon on it before and after fitting (``l1_before``, ``l1_after``) and the final training loss.
    ``fixed_g`` (n,) bool: samples whose action sensitivity g is not learned from, only their b (the steps the
    safeguard corrected, with ``lookahead_g_fit: uncorrected``).
    """
    n, K = obs.shape[0], len(net.horizons)
    act_shape = (n, K, net.act_dim) if act.ndim == 3 else (n, net.act_dim)
    for name, x, shape in (("act", act, act_shape), ("targets", targets, (n, K)), ("valid", valid, (n, K))):
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} has shape {tuple(x.shape)}; expected {shape} to match obs")
    if fixed_g is not None and tuple(fixed_g.shape) != (n,):
        raise ValueError(f"fixed_g has shape {tuple(fixed_g.shape)}; expected ({n},) to match obs")
    sub = (lambda idx: None) if fixed_g is None else (lambda idx: fixed_g[idx])  # noqa: E731
    perm = torch.randperm(n, generator=generator)
    n_hold = int(round(holdout * n)) if n > 1 else 0
    hold, train = perm[:n_hold], perm[n_hold:]
    valid = valid.to(obs.dtype)
    with torch.no_grad():
        before = lookahead_loss(net, obs[hold], act[hold], targets[hold], valid[hold])[1]
    loss = torch.zeros(())
    for _ in range(iters):
        idx = train[torch.randint(len(train), (min(batch_size, len(train)),), generator=generator)]
        loss, _ = lookahead_loss(net, obs[idx], act[idx], targets[idx], valid[idx], sub(idx))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        after = lookahead_loss(net, obs[hold], act[hold], targets[hold], valid[hold])[1]
    return {"l1_before": before.numpy(), "l1_after": after.numpy(), "train_loss": float(loss.detach())}
