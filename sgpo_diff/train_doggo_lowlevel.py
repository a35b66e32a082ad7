"""Train the Doggo low-level residual policy with the project's TRPO and save it to envs_bullet/assets/.

It lives on the training side: envs_bullet holds the low level's deployment code (envs_bullet.doggo.lowlevel, the
waypoint episodes it trains on) and the shipped weights, and imports nothing of sgpo_diff.

    python -m sgpo_diff.train_doggo_lowlevel [--seed 0] [--iters 60] [--steps 4000] [--out PATH]

Each iteration collects `steps` control steps of WaypointEnv episodes (250 steps = 5 s each, truncated; terminated
on a fall), computes GAE(gamma=0.99, lambda=0.95) advantages with a ValueNet critic, and takes one TRPO step
(sgpo_diff.algos.trpo.TRPO: KL radius delta = 0.01). The observation normaliser's statistics are updated after each
collection. The seed fixes torch's and numpy's generators, so the run is reproducible on one machine. At the end the
deterministic policy is measured with envs_bullet.doggo.lowlevel.waypoint_success and the weights are saved.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from importlib import resources
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from envs_bullet.doggo.lowlevel import ACT_DIM, OBS_DIM, WEIGHTS, MLPPolicy, WaypointEnv, waypoint_success
from sgpo_diff.algos.trpo import TRPO
from sgpo_diff.buffer import Batch, gae
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer, ValueNet, fit_critic

EPISODE_STEPS = 250
GAMMA, LAM = 0.99, 0.95
TRPO_CFG = SimpleNamespace(delta=0.01, damping=0.1, cg_iters=10, backtrack_coef=0.8, max_backtracks=10)


def export(policy: GaussianPolicy, normalizer: ObsNormalizer) -> dict[str, np.ndarray]:
    """The arrays MLPPolicy loads: Linear weights (in x out), biases, normaliser mean and variance."""
    linears = [m for m in policy.mu if isinstance(m, torch.nn.Linear)]
    out: dict[str, np.ndarray] = {"num_layers": np.array(len(linears))}
    for i, lin in enumerate(linears):
        out[f"w{i}"] = lin.weight.detach().numpy().T.astype(np.float32)
        out[f"b{i}"] = lin.bias.detach().numpy().astype(np.float32)
    out["obs_mean"] = normalizer.mean.numpy().copy()
    out["obs_var"] = normalizer.var.numpy().copy()
    out["log_std"] = policy.log_std.detach().numpy().copy()
    return out


def _batch(**given) -> Batch:
    """A Batch for TRPO.update (which reads obs, act, logp, adv); the cost-side fields are zeros (no costs here)."""
    n = given["obs"].shape[0]
    for f in dataclasses.fields(Batch):
        if f.name not in given:
            given[f.name] = 0.0 if str(f.type) == "float" else torch.zeros(n)
    return Batch(**given)


def train(seed: int = 0, iters: int = 60, steps: int = 4000, log=print) -> dict[str, np.ndarray]:
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    policy = GaussianPolicy(OBS_DIM, ACT_DIM, hidden=(64, 64), log_std_init=-1.0)
    critic = ValueNet(OBS_DIM)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=1e-3)
    normalizer = ObsNormalizer(OBS_DIM)
    trpo = TRPO(policy, TRPO_CFG, gen)
    env = WaypointEnv()
    raw = env.reset(np.random.default_rng(rng.integers(2**63)))
    ep_t, ep_ret, returns, falls = 0, 0.0, [], 0
    start = time.perf_counter()
    for it in range(iters):
        obs_raw, obs_n, acts, logps, rews = [], [], [], [], []
        terminal, ends, boot = np.zeros(steps), np.zeros(steps), {}
        for t in range(steps):
            o = normalizer.normalize(raw)
            with torch.no_grad():
                a = policy.sample(o[None], gen)[0]
                logp = policy.log_prob(o[None], a[None])[0]
            nxt, r, fallen, _ = env.step(a.numpy().astype(np.float64))
            obs_raw.append(raw), obs_n.append(o), acts.append(a), logps.append(float(logp)), rews.append(r)
            ep_t, ep_ret = ep_t + 1, ep_ret + r
            raw = nxt
            if fallen or ep_t >= EPISODE_STEPS:
                terminal[t], ends[t] = float(fallen), 1.0
                if not fallen:
                    boot[t] = normalizer.normalize(nxt)
                falls += int(fallen)
                returns.append(ep_ret)
                ep_t, ep_ret = 0, 0.0
                raw = env.reset(np.random.default_rng(rng.integers(2**63)))
        obs_t = torch.stack(obs_n)
        with torch.no_grad():
            v = critic(obs_t).numpy().astype(np.float64)
            nxt_v = np.append(v[1:], float(critic(normalizer.normalize(raw)[None])[0]))
            for t in range(steps):
                if ends[t]:
                    nxt_v[t] = 0.0 if terminal[t] else float(critic(boot[t][None])[0])
        adv, ret = gae(np.array(rews)[:, None], v[:, None], nxt_v[:, None], ends[:, None], GAMMA, LAM)
        adv, ret = adv[:, 0], ret[:, 0]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        act_t = torch.stack(acts)
        batch = _batch(obs=obs_t, act=act_t, act_exec=act_t, logp=torch.tensor(logps, dtype=torch.float32),
                       adv=torch.as_tensor(adv, dtype=torch.float32), ret=torch.as_tensor(ret, dtype=torch.float32),
                       gamma=GAMMA)
        stats = trpo.update(batch)
        vloss = fit_critic(critic, critic_opt, obs_t, batch.ret, epochs=5, minibatches=8, generator=gen)
        normalizer.update(np.stack(obs_raw))
        recent = returns[-16:]
        log(f"iter {it + 1:3d}/{iters}  return {np.mean(recent) if recent else float('nan'):7.2f}  "
            f"falls {falls:3d}  kl {stats['kl']:.4f}  backtracks {stats['backtracks']:2d}  vloss {vloss:.3f}  "
            f"{time.perf_counter() - start:5.0f} s")
    env.close()
    return export(policy, normalizer)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iters", type=int, default=60)
    parser.add_argument("--steps", type=int, default=4000, help="control steps per iteration")
    parser.add_argument("--out", type=Path, default=None, help="default: envs_bullet/assets/" + WEIGHTS)
    args = parser.parse_args()
    arrays = train(args.seed, args.iters, args.steps)
    out = args.out or Path(str(resources.files("envs_bullet"))) / "assets" / WEIGHTS
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **arrays)
    print(f"saved {out}")
    for name, policy in (("gait generator alone", None), ("trained residual policy", MLPPolicy(arrays))):
        print(f"{name}: {waypoint_success(policy)}")


if __name__ == "__main__":
    main()
