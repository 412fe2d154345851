# A local cluster: one learner and two actors on a private network.
#   bash deploy/build-image.sh
#   docker-compose -f deploy/docker-compose.yml up --scale actor=2 \
#     --abort-on-container-exit --exit-code-from learner
# The learner writes its run folder to the `runs` volume; `boxpush act --policy
# http://127.0.0.1:50051 ...` queries the policy from the host. At the end of its budget the
# learner tells the actors the run is complete; they and it exit 0, so `up
# --exit-code-from learner` returns 0. With TLS: add `-f deploy/docker-compose.tls.yml`.
version: "3.8"
services:
  learner:
    image: boxpush:dev
    command: ["learner", "--listen", "0.0.0.0:50051", "--scenario", "${SCENARIO:-warehouse}",
              "--algo", "${ALGO:-mappo}", "--set", "run.total_timesteps=${STEPS:-10000000}",
              "--run-dir", "/runs/compose", "--resume", "--quiet"]
    ports: ["127.0.0.1:50051:50051"]
    volumes: ["runs:/runs"]
    environment:
      BOXPUSH_TOKEN: "${BOXPUSH_TOKEN:-}"
    stop_signal: SIGTERM
    stop_grace_period: 30s
  actor:
    image: boxpush:dev
    command: ["actor", "--learner", "http://learner:50051"]
    environment:
      BOXPUSH_TOKEN: "${BOXPUSH_TOKEN:-}"
    depends_on: [learner]
    deploy:
      replicas: 2
    stop_signal: SIGTERM
volumes:
  runs: {}
