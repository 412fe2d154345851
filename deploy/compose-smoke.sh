#!/usr/bin/env bash
# Runs the compose cluster on push-one for a small budget, queries the policy from the host
# while it trains, and checks that the cluster comes down by itself with exit code 0 when the
# learner finishes (actors hear that the run is complete and exit 0 too).
#   TLS=1 bash deploy/compose-smoke.sh   also makes certificates with `boxpush certs` and runs
#                                        the cluster with deploy/docker-compose.tls.yml.
# Needs the image from build-image.sh and the host binary (target/release/boxpush).
set -euo pipefail
cd "$(dirname "$0")"
export SCENARIO=push-one STEPS=${STEPS:-300000}
bp=../target/release/boxpush
p=boxpush-smoke
files=(-f docker-compose.yml)
url=http://127.0.0.1:50051
tls=()
if [ "${TLS:-0}" = 1 ]; then
  rm -rf certs && "$bp" certs --out certs --hosts learner,localhost,127.0.0.1 >/dev/null
  files+=(-f docker-compose.tls.yml)
  url=https://localhost:50051
  tls=(--tls-ca certs/ca.pem)
fi
dc() { docker-compose -p "$p" "${files[@]}" "$@"; }
trap 'dc down -v >/dev/null 2>&1 || true' EXIT
dc down -v >/dev/null 2>&1 || true
dc up --scale actor=2 --abort-on-container-exit --exit-code-from learner > /tmp/boxpush-compose.log 2>&1 &
up=$!
# The observation of push-one, from the policy's own description (obs_dim floats).
for _ in $(seq 90); do
  info=$("$bp" act --policy "$url" "${tls[@]}" --describe 2>/dev/null || true)
  [ -n "$info" ] && break
  sleep 1
done
dim=$(echo "$info" | sed -n 's/.*"obs_dim":\([0-9]*\).*/\1/p')
python3 -c "import json; print(json.dumps({'obs': [[0.1] * $dim]}))" > /tmp/boxpush-obs.json
queried=0
for _ in $(seq 120); do
  out=$("$bp" act --policy "$url" "${tls[@]}" --obs-json /tmp/boxpush-obs.json --deterministic 2>/dev/null || true)
  v=$(echo "$out" | sed -n 's/.*"policy_version":\([0-9]*\).*/\1/p')
  if [ -n "$v" ] && [ "$v" -gt 0 ]; then
    echo "compose cluster trained to policy version $v: $out"
    queried=1
    break
  fi
  sleep 1
done
[ "$queried" = 1 ] || { tail -30 /tmp/boxpush-compose.log; echo "no trained policy to query" >&2; exit 1; }
code=0
wait "$up" || code=$?
grep -E "run complete|actor exiting|final checkpoint" /tmp/boxpush-compose.log | tail -4 || true
if [ "$code" != 0 ]; then
  tail -30 /tmp/boxpush-compose.log
  echo "compose exited with $code" >&2
  exit 1
fi
echo "compose cluster finished its budget and came down with exit code 0"
