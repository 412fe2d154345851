#!/usr/bin/env bash
# A chaos soak of the compose cluster; see deploy/chaos.py for the faults and the account.
#   bash deploy/chaos.sh --minutes M [--scenario S] [--actors N] [--seed K] [--out DIR] [--check]
# Writes DIR/chaos-report.json (default DIR: runs/chaos-<time>). Builds the image and the host
# binary (for the final eval) when they are missing.
set -euo pipefail
cd "$(dirname "$0")/.."
# The image's static binary also serves the host side (queries, the final eval).
docker image inspect boxpush:dev >/dev/null 2>&1 || bash deploy/build-image.sh
[ -x target/x86_64-unknown-linux-gnu/release/boxpush ] || [ -x target/release/boxpush ] ||
  bash deploy/build-image.sh
exec python3 deploy/chaos.py "$@"
