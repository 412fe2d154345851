# boxpush in an image with nothing but the binary. Built FROM scratch (never pulled), from the
# statically linked release binary that deploy/build-image.sh compiles:
#   RUSTFLAGS='-C target-feature=+crt-static --cfg getrandom_backend="linux_getrandom"' \
#     cargo build --release --target x86_64-unknown-linux-gnu
# No `# syntax=` line: BuildKit would try to pull a frontend image.
FROM scratch
COPY target/x86_64-unknown-linux-gnu/release/boxpush /boxpush
# The run folder's mount point, owned by the numeric user below: a named volume mounted here
# starts with this owner, so the learner can write its run without root.
COPY --chown=65532:65532 deploy/image/runs /runs
ENV RAYON_NUM_THREADS=1
# A numeric non-root user (there is no /etc/passwd in the image).
USER 65532:65532
ENTRYPOINT ["/boxpush"]
