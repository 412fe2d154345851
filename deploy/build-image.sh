#!/usr/bin/env bash
# Builds the static binary and the FROM-scratch image `boxpush:dev`.
set -euo pipefail
cd "$(dirname "$0")/.."
# crt-static makes a static-pie glibc binary; getrandom's linux_getrandom backend avoids the
# dlsym lookup that fails in static binaries. --target keeps RUSTFLAGS off proc-macros.
RUSTFLAGS='-C target-feature=+crt-static --cfg getrandom_backend="linux_getrandom"' \
  cargo build --release --target x86_64-unknown-linux-gnu --bin boxpush
docker build -f deploy/Dockerfile -t boxpush:dev .
