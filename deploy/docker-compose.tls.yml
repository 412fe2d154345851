# TLS for the compose cluster: layer this file over docker-compose.yml.
#   target/release/boxpush certs --out deploy/certs --hosts learner,localhost,127.0.0.1
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.tls.yml up --scale actor=2
# The learner serves with the server certificate; actors (and the host, with
# `--tls-ca deploy/certs/ca.pem` and https://localhost:50051) verify it against the private CA.
# CERTS overrides the folder (default: deploy/certs next to this file).
version: "3.8"
services:
  learner:
    environment:
      BOXPUSH_TLS_CERT: /certs/server.pem
      BOXPUSH_TLS_KEY: /certs/server-key.pem
    volumes: ["${CERTS:-./certs}:/certs:ro"]
  actor:
    command: ["actor", "--learner", "https://learner:50051"]
    environment:
      BOXPUSH_TLS_CA: /certs/ca.pem
    volumes: ["${CERTS:-./certs}:/certs:ro"]
