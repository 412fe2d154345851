# A local cluster: one learner and N actors on a private network.
#   bash deploy/build-image.sh
#   docker compose -f deploy/docker-compose.yml up -d --scale actor=2     (or docker-compose)
# The learner trains to its budget, then keeps serving the final policy (--serve-after-done):
# `boxpush act --policy http://127.0.0.1:50051 ...` queries it from the host, and
# `boxpush health` (the healthcheck) reports SERVING throughout. At the end of the budget the
# actors hear the run is complete and exit 0; `restart: on-failure` restarts a crashed process
# (the learner with --resume) but not a finished one. Each actor's id is its container's
# hostname, stable across restarts of that container. With TLS: add
# `-f deploy/docker-compose.tls.yml`. The run folder lives in the `runs` volume.
services:
  learner:
    image: ${IMAGE:-boxpush:dev}
    command: ["learner", "--listen", "0.0.0.0:50051", "--scenario", "${SCENARIO:-warehouse}",
              "--algo", "${ALGO:-mappo}", "--set", "run.total_timesteps=${STEPS:-10000000}",
              "--set", "run.checkpoint_interval=${CHECKPOINT_INTERVAL:-20}",
              "--run-dir", "/runs/compose", "--resume", "--serve-after-done", "--quiet"]
    ports: ["127.0.0.1:${PORT:-50051}:50051"]
    volumes: ["runs:/runs"]
    environment:
      BOXPUSH_TOKEN: "${BOXPUSH_TOKEN:-}"
      BOXPUSH_LOG_FORMAT: "${LOG_FORMAT:-text}"
      RUST_LOG: "${LEARNER_LOG:-info}"
    healthcheck:
      test: ["CMD", "/boxpush", "health", "--addr", "http://127.0.0.1:50051"]
      interval: 2s
      timeout: 5s
      retries: 60
    restart: on-failure
    stop_signal: SIGTERM
    stop_grace_period: 30s
  actor:
    image: ${IMAGE:-boxpush:dev}
    command: ["actor", "--learner", "http://learner:50051", "--id-from-host"]
    environment:
      BOXPUSH_TOKEN: "${BOXPUSH_TOKEN:-}"
      BOXPUSH_LOG_FORMAT: "${LOG_FORMAT:-text}"
      RUST_LOG: "${ACTOR_LOG:-info}"
    depends_on:
      learner: {condition: service_healthy}
    restart: on-failure
    stop_signal: SIGTERM
    stop_grace_period: 15s
volumes:
  runs: {}
