# boxpush in an image with nothing but the binary. Built FROM scratch (never pulled), from the
# statically linked release binary that deploy/build-image.sh compiles:
#   RUSTFLAGS='-C target-feature=+crt-static --cfg getrandom_backend="linux_getrandom"' \
#     cargo build --release --target x86_64-unknown-linux-gnu
# No `# syntax=` line: BuildKit would try to pull a frontend image.
FROM scratch
COPY target/x86_64-unknown-linux-gnu/release/boxpush /boxpush
ENV RAYON_NUM_THREADS=1
ENTRYPOINT ["/boxpush"]
