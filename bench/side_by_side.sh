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
# m LABEL CMD...: one measurement; a failure is reported as a line and the others still run.
m() {
  local label=$1; shift
  "$@" | tag "$label" || echo "{\"what\": \"$label\", \"error\": \"failed; rerun it alone to see why\"}"
}
for b in 16 1024; do
  m "boxpush sim transport B=$b" "$bp" bench sim --scenario transport --envs $b --steps 200 --threads 1 --json
  m "vmas transport B=$b" "$py" bench/peers/vmas_sim.py --scenario transport --envs $b --steps 200 --threads 1
done
for d in normal beta; do
  m "boxpush update $d" "$bp" bench update --algo ippo --obs-dim 30 --act-dim 2 --batch 2048 --minibatch 64 --epochs 10 --hidden 64 --dist $d --json
  m "torch update $d" "$py" bench/peers/torch_update.py --obs-dim 30 --act-dim 2 --batch 2048 --minibatch 64 --epochs 10 --hidden 64 --dist $d
done
m "boxpush grpc" "$bp" bench grpc --scenario warehouse --seconds 3 --json
m "benchmarl mappo transport 60s" "$py" bench/peers/benchmarl_train.py --task transport --algo mappo --seconds 60 --threads 2
m "boxpush train transport mappo --actors 2" "$bp" train --scenario transport --algo mappo --actors 2 --quiet --set run.total_timesteps=1500000 --run-dir "$(mktemp -d)/run"
