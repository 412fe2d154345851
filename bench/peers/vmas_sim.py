"""VMAS transport throughput with random actions, the peer of `boxpush bench sim`.

Usage: python vmas_sim.py --envs 1024 --steps 200 --threads 1 [--scenario transport]
Prints one JSON line: env_steps_per_s (env steps = batch envs x steps), agent_steps_per_s.
"""
import argparse
import json
import time

import torch
import vmas


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--scenario", default="transport")
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--warmup", type=int, default=10)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    env = vmas.make_env(a.scenario, num_envs=a.envs, device="cpu", continuous_actions=True, seed=0)
    gen = torch.Generator().manual_seed(0)

    def act():
        return [torch.rand((a.envs, env.get_agent_action_size(ag)), generator=gen) * 2 - 1 for ag in env.agents]

    env.reset()
    for _ in range(a.warmup):
        env.step(act())
    t0 = time.perf_counter()
    for _ in range(a.steps):
        env.step(act())
    dt = time.perf_counter() - t0
    n_agents = len(env.agents)
    print(json.dumps({
        "peer": "vmas", "vmas_version": vmas.__version__, "torch_version": torch.__version__,
        "scenario": a.scenario, "envs": a.envs, "steps": a.steps, "threads": a.threads,
        "env_steps_per_s": a.envs * a.steps / dt, "agent_steps_per_s": a.envs * a.steps * n_agents / dt,
    }))


if __name__ == "__main__":
    main()
