#!/usr/bin/env bash
# Runs the compose cluster on push-one, waits until both actors registered and the policy the
# learner serves has advanced past version 0, queries it from the host, then tears it down.
# Needs the image from build-image.sh and the host binary (target/release/boxpush).
set -euo pipefail
cd "$(dirname "$0")"
export SCENARIO=push-one
p=boxpush-smoke
dc() { docker-compose -p "$p" -f docker-compose.yml "$@"; }
trap 'dc down -v >/dev/null 2>&1 || true' EXIT
dc up -d --scale actor=2
for _ in $(seq 90); do
  [ "$(dc logs learner 2>/dev/null | grep -c 'actor registered' || true)" -ge 2 ] && break
  sleep 1
done
echo '{"obs": [[0.1,0.1,0,0,1,0,0,0.8,1,2,0.5,0.5,0,0,1,1,0.5,0.5,0,0,1]]}' > /tmp/boxpush-obs.json
for _ in $(seq 90); do
  out=$(../target/release/boxpush act --policy http://127.0.0.1:50051 --obs-json /tmp/boxpush-obs.json --deterministic 2>/dev/null || true)
  v=$(echo "$out" | sed -n 's/.*"policy_version":\([0-9]*\).*/\1/p')
  if [ -n "$v" ] && [ "$v" -gt 0 ]; then
    echo "compose cluster trained to policy version $v: $out"
    dc stop -t 30 learner >/dev/null
    dc logs learner | grep -E "checkpoint|signal" | tail -2
    exit 0
  fi
  sleep 1
done
dc ps; dc logs learner | tail -15
echo "compose cluster did not train" >&2
exit 1
