#!/usr/bin/env bash
# Builds the static binary and the FROM-scratch image `boxpush:dev`.
set -euo pipefail
cd "$(dirname "$0")/.."
# crt-static makes a static-pie glibc binary; getrandom's linux_getrandom backend avoids the
# dlsym lookup that fails in static binaries. --target keeps RUSTFLAGS off proc-macros.
# SKIP_BUILD=1 packs the binary already there (.ci/test builds it with the same flags).
bin=target/x86_64-unknown-linux-gnu/release/boxpush
if [ "${SKIP_BUILD:-0}" != 1 ] || [ ! -x "$bin" ]; then
  RUSTFLAGS='-C target-feature=+crt-static --cfg getrandom_backend="linux_getrandom"' \
    cargo build --release --target x86_64-unknown-linux-gnu --bin boxpush
fi
docker build -f deploy/Dockerfile -t boxpush:dev .
