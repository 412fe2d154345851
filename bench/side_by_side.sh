#!/usr/bin/env bash
# Speed of boxpush against its peers, measured one after the other in one run on this machine.
#   PEERS=/path/to/venv bash bench/side_by_side.sh > side_by_side.jsonl
# PEERS is a venv with torch, vmas==1.5.2 and benchmarl==1.5.2 from PyPI (outside the repo):
#   python3 -m venv ../peers-venv && ../peers-venv/bin/pip install torch vmas==1.5.2 benchmarl==1.5.2
# Each line is one JSON measurement tagged with what it is.
set -euo pipefail
cd "$(dirname "$0")/.."
bp=target/release/boxpush
py="${PEERS:?set PEERS to the peers venv}/bin/python"
tag() { python3 -c 'import json,sys; d=json.loads(sys.stdin.read().strip().splitlines()[-1]); d["what"]=sys.argv[1]; print(json.dumps(d))' "$1"; }
for b in 16 1024; do
  "$bp" bench sim --scenario transport --envs $b --steps 200 --threads 1 --json | tag "boxpush sim transport B=$b"
  "$py" bench/peers/vmas_sim.py --scenario transport --envs $b --steps 200 --threads 1 | tag "vmas transport B=$b"
done
for d in normal beta; do
  "$bp" bench update --algo ippo --obs-dim 30 --act-dim 2 --batch 2048 --minibatch 64 --epochs 10 --hidden 64 --dist $d --json | tag "boxpush update $d"
  "$py" bench/peers/torch_update.py --obs-dim 30 --act-dim 2 --batch 2048 --minibatch 64 --epochs 10 --hidden 64 --dist $d | tag "torch update $d"
done
"$bp" bench grpc --scenario warehouse --seconds 3 --json | tag "boxpush grpc"
"$py" bench/peers/benchmarl_train.py --task transport --algo mappo --seconds 60 --threads 2 | tag "benchmarl mappo transport 60s"
