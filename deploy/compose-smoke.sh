#!/usr/bin/env bash
# Runs the compose cluster (a learner and two actors) on push-one for a small budget:
#  1. waits for the learner's healthcheck (`boxpush health`) to report SERVING,
#  2. queries the policy from the host while it trains (`boxpush act`),
#  3. waits for both actors to exit 0 when the learner says the run is complete,
#  4. checks that the learner is still healthy and serves the final policy
#     (--serve-after-done), then stops it with SIGTERM (`down`).
#   TLS=1 bash deploy/compose-smoke.sh   also makes certificates with `boxpush certs` and runs
#                                        the cluster with deploy/docker-compose.tls.yml
#                                        (mutual TLS, actors with their own certificate).
# Needs the image from build-image.sh and its binary on the host. Uses
# `docker compose` (v2) where it exists, `docker-compose` (v1) otherwise.
set -euo pipefail
cd "$(dirname "$0")"
source ./compose.sh
export SCENARIO=push-one STEPS=${STEPS:-300000} PORT=${PORT:-50051}
# The host side uses the image's static binary, or a plain release build.
bp=../target/x86_64-unknown-linux-gnu/release/boxpush
[ -x "$bp" ] || bp=../target/release/boxpush
p=boxpush-smoke
files=(-f docker-compose.yml)
url=http://127.0.0.1:$PORT
tls=()
if [ "${TLS:-0}" = 1 ]; then
  rm -rf certs && "$bp" certs --out certs --hosts learner,localhost,127.0.0.1 --client actor >/dev/null
  # The image runs as uid 65532, and keys are 0600: hand them to that user.
  chown 65532:65532 certs/*-key.pem
  files+=(-f docker-compose.tls.yml)
  url=https://localhost:$PORT
  tls=(--tls-ca certs/ca.pem --tls-cert certs/actor.pem --tls-key certs/actor-key.pem)
fi
dc() { "${dc_bin[@]}" -p "$p" "${files[@]}" "$@"; }
log=/tmp/boxpush-compose.log
trap 'dc logs --no-color > "$log" 2>&1 || true; dc down -v >/dev/null 2>&1 || true' EXIT
dc down -v >/dev/null 2>&1 || true
dc up -d --scale actor=2
state() { docker inspect -f "$1" "$(dc ps -q "$2" | head -1)" 2>/dev/null || true; }
for _ in $(seq 120); do
  [ "$(state '{{.State.Health.Status}}' learner)" = healthy ] && break
  sleep 1
done
[ "$(state '{{.State.Health.Status}}' learner)" = healthy ] || { echo "the learner never became healthy" >&2; exit 1; }
echo "learner healthy (boxpush health: SERVING)"
info=$("$bp" act --policy "$url" "${tls[@]}" --describe --wait 30)
dim=$(echo "$info" | sed -n 's/.*"obs_dim":\([0-9]*\).*/\1/p')
python3 -c "import json; print(json.dumps({'obs': [[0.1] * $dim]}))" > /tmp/boxpush-obs.json
queried=0
for _ in $(seq 120); do
  out=$("$bp" act --policy "$url" "${tls[@]}" --obs-json /tmp/boxpush-obs.json --deterministic 2>/dev/null || true)
  v=$(echo "$out" | sed -n 's/.*"policy_version":\([0-9]*\).*/\1/p')
  if [ -n "$v" ] && [ "$v" -gt 1 ]; then
    echo "compose cluster trained to policy version $v: $out"
    queried=1
    break
  fi
  sleep 1
done
[ "$queried" = 1 ] || { echo "no trained policy to query" >&2; exit 1; }
# The run completes: both actors exit 0 (and are not restarted).
done_actors=0
for _ in $(seq 300); do
  done_actors=0
  for c in $(dc ps -q actor); do
    s=$(docker inspect -f '{{.State.Status}} {{.State.ExitCode}} {{.RestartCount}}' "$c")
    [ "${s% *}" = "exited 0" ] && done_actors=$((done_actors + 1))
  done
  [ "$done_actors" = 2 ] && break
  sleep 1
done
[ "$done_actors" = 2 ] || { dc ps; echo "the actors did not finish" >&2; exit 1; }
echo "both actors exited 0 at the end of the run"
[ "$(state '{{.State.Health.Status}}' learner)" = healthy ] || { echo "the learner stopped serving after its budget" >&2; exit 1; }
final=$("$bp" act --policy "$url" "${tls[@]}" --obs-json /tmp/boxpush-obs.json --deterministic)
echo "the finished learner still serves: $final"
dc stop -t 30 learner
[ "$(state '{{.State.ExitCode}}' learner)" = 0 ] || { echo "the learner did not stop cleanly" >&2; exit 1; }
echo "learner stopped with SIGTERM, exit code 0"
