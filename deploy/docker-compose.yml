# A local cluster: one learner and two actors on a private network.
#   bash deploy/build-image.sh && docker-compose -f deploy/docker-compose.yml up
# The learner writes its run folder to the `runs` volume; `boxpush act --policy
# http://127.0.0.1:50051 ...` queries the policy from the host.
version: "3.8"
services:
  learner:
    image: boxpush:dev
    command: ["learner", "--listen", "0.0.0.0:50051", "--scenario", "${SCENARIO:-warehouse}",
              "--algo", "${ALGO:-ippo}", "--run-dir", "/runs/compose", "--resume", "--quiet"]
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
