"""BenchMARL + VMAS training throughput, the peer of `boxpush train` / `bench train`.

Runs BenchMARL's MAPPO (or IPPO) on a VMAS task with BenchMARL's default experiment and model
configs (6000 frames per iteration from 10 vectorised envs, 45 minibatch iterations of 400
frames, 2x256 MLPs) on the CPU, stops after the first iteration that ends past --seconds of
wall time, and prints one JSON line: frames (env steps) per second over whole iterations
(collection + training).

Usage: python benchmarl_train.py --task transport --algo mappo --seconds 60 [--threads 2]
"""
import argparse
import json
import tempfile
import time

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.environments import VmasTask
from benchmarl.experiment import Callback, Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig


class Stop(Exception):
    pass


class Clock(Callback):
    def __init__(self, seconds):
        super().__init__()
        self.seconds = seconds
        self.t0 = time.perf_counter()
        self.frames = 0
        self.pending = 0
        self.end = None

    def on_batch_collected(self, batch):
        self.pending = batch.numel()

    def on_train_end(self, training_td, group):
        # Called once per group after its optimiser steps: the iteration is complete.
        self.frames += self.pending
        self.pending = 0
        self.end = time.perf_counter()
        if self.end - self.t0 >= self.seconds:
            raise Stop()


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="transport")
    p.add_argument("--algo", default="mappo")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    exp = ExperimentConfig.get_from_yaml()
    exp.sampling_device = "cpu"
    exp.train_device = "cpu"
    exp.loggers = []
    exp.create_json = False
    exp.render = False
    exp.evaluation = False
    exp.checkpoint_interval = 0
    exp.checkpoint_at_end = False
    exp.save_folder = tempfile.mkdtemp()
    exp.max_n_frames = 10**9
    task = getattr(VmasTask, a.task.upper()).get_from_yaml()
    algo = (MappoConfig if a.algo == "mappo" else IppoConfig).get_from_yaml()
    model = MlpConfig.get_from_yaml()
    clock = Clock(a.seconds)
    experiment = Experiment(task=task, algorithm_config=algo, model_config=model,
                            critic_model_config=model, seed=a.seed, config=exp, callbacks=[clock])
    clock.t0 = time.perf_counter()
    try:
        experiment.run()
    except Stop:
        pass
    wall = (clock.end or time.perf_counter()) - clock.t0
    print(json.dumps({
        "peer": "benchmarl", "task": a.task, "algo": a.algo, "threads": a.threads,
        "frames": clock.frames, "wall_s": wall, "frames_per_s": clock.frames / wall,
    }))


if __name__ == "__main__":
    main()
