"""The PPO update of `boxpush bench update`, in PyTorch (cleanrl's ppo_continuous_action.py
update), on synthetic data of the same shapes: 2-layer tanh MLP actor (state-independent
log-std Normal, or Beta on [-1, 1]) and critic, clipped surrogate + 0.5 value loss, Adam
(lr 3e-4, eps 1e-5), global grad-norm clip 0.5, advantage normalisation per minibatch.

Usage: python torch_update.py --obs-dim 30 --act-dim 2 --batch 2048 --minibatch 64 \
           --epochs 10 --hidden 64 [--dist normal|beta] [--threads 1] [--repeats 3]
Prints one JSON line with ms_per_update (GAE on the batch plus every epoch).
"""
import argparse
import json
import time

import numpy as np
import torch
import torch.nn as nn
from torch.distributions import Beta, Normal


def layer(i, o, std=np.sqrt(2)):
    m = nn.Linear(i, o)
    nn.init.orthogonal_(m.weight, std)
    nn.init.constant_(m.bias, 0.0)
    return m


class Agent(nn.Module):
    def __init__(self, obs, act, hidden, dist):
        super().__init__()
        self.dist = dist
        self.critic = nn.Sequential(layer(obs, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, 1, 1.0))
        out = act if dist == "normal" else 2 * act
        self.actor = nn.Sequential(layer(obs, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, out, 0.01))
        self.logstd = nn.Parameter(torch.full((1, act), -0.5))
        self.act = act

    def evaluate(self, x, a):
        h = self.actor(x)
        if self.dist == "normal":
            d = Normal(h, self.logstd.expand_as(h).exp())
            lp = d.log_prob(a).sum(1)
        else:
            al = 1 + nn.functional.softplus(h[:, : self.act])
            be = 1 + nn.functional.softplus(h[:, self.act :])
            d = Beta(al, be)
            lp = d.log_prob(((a + 1) / 2).clamp(1e-6, 1 - 1e-6)).sum(1)
        return lp, d.entropy().sum(1), self.critic(x).squeeze(1)


def main():
    p = argparse.ArgumentParser()
    for k, v in [("obs-dim", 30), ("act-dim", 2), ("batch", 2048), ("minibatch", 64), ("epochs", 10), ("hidden", 64), ("threads", 1), ("repeats", 3)]:
        p.add_argument("--" + k, type=int, default=v)
    p.add_argument("--dist", default="normal")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    agent = Agent(a.obs_dim, a.act_dim, a.hidden, a.dist)
    opt = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5)
    n = a.batch

    def update():
        obs = torch.rand(n, a.obs_dim) * 2 - 1
        act = (torch.rand(n, a.act_dim) * 2 - 1) * (0.99 if a.dist == "beta" else 1.0)
        logp = torch.full((n,), -1.5)
        rew = torch.rand(n) * 2 - 1
        done = torch.zeros(n)
        done[199::200] = 1
        with torch.no_grad():
            v = agent.critic(obs).squeeze(1)
            adv = torch.zeros(n)
            last = 0.0
            for t in reversed(range(n)):
                nv = v[t + 1] if t + 1 < n else 0.0
                delta = rew[t] + 0.99 * nv * (1 - done[t]) - v[t]
                last = delta + 0.99 * 0.95 * (1 - done[t]) * last
                adv[t] = last
            ret = adv + v
        idx = np.arange(n)
        for _ in range(a.epochs):
            np.random.shuffle(idx)
            for s in range(0, n, a.minibatch):
                mb = idx[s : s + a.minibatch]
                lp, ent, nv = agent.evaluate(obs[mb], act[mb])
                ratio = (lp - logp[mb]).exp()
                mba = adv[mb]
                mba = (mba - mba.mean()) / (mba.std() + 1e-8)
                pg = torch.max(-mba * ratio, -mba * ratio.clamp(0.8, 1.2)).mean()
                vl = 0.5 * ((nv - ret[mb]) ** 2).mean()
                loss = pg - 0.0 * ent.mean() + 0.5 * vl
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()

    update()
    times = []
    for _ in range(a.repeats):
        t = time.perf_counter()
        update()
        times.append((time.perf_counter() - t) * 1e3)
    print(json.dumps({
        "peer": "pytorch", "torch_version": torch.__version__, "threads": a.threads, "dist": a.dist,
        "obs_dim": a.obs_dim, "act_dim": a.act_dim, "batch": a.batch, "minibatch": a.minibatch,
        "epochs": a.epochs, "hidden": a.hidden, "ms_per_update": sum(times) / len(times), "ms_min": min(times),
    }))


if __name__ == "__main__":
    main()
