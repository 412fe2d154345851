#!/usr/bin/env bash
# Runs the compose cluster for a while and checks that the learner trained and that the policy
# answers from the host. Needs the image from build-image.sh.
set -euo pipefail
cd "$(dirname "$0")"
export SCENARIO=push-one
project=boxpush-smoke
docker-compose -p $project -f docker-compose.yml up -d --scale actor=2
trap 'docker-compose -p $project -f docker-compose.yml down -v' EXIT
for _ in $(seq 60); do
  n=$(docker-compose -p $project -f docker-compose.yml exec -T learner /boxpush --version >/dev/null 2>&1; \
      docker-compose -p $project -f docker-compose.yml logs learner 2>/dev/null | grep -c "registered" || true)
  [ "$n" -ge 2 ] && break
  sleep 1
done
sleep 20
docker-compose -p $project -f docker-compose.yml logs learner | tail -5
echo '{"obs": [[0.1,0.1,0,0,1,0,0,0.8,1,2,0.5,0.5,0,0,1,1,0.5,0.5,0,0,1]]}' > /tmp/boxpush-obs.json
../target/release/boxpush act --policy http://127.0.0.1:50051 --obs-json /tmp/boxpush-obs.json
