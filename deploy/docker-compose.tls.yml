# TLS for the compose cluster (mutual: actors present a client certificate), layered over
# docker-compose.yml. The learner gets its certificate and key and the CA; the actors get the
# CA and their own client certificate only:
#   target/release/boxpush certs --out deploy/certs --hosts learner,localhost,127.0.0.1 --client actor
#   chown 65532:65532 deploy/certs/*-key.pem     # the image's user reads its key (0600)
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.tls.yml up -d --scale actor=2
# CERTS overrides the folder (default: deploy/certs next to this file).
services:
  learner:
    environment:
      BOXPUSH_TLS_CERT: /certs/server.pem
      BOXPUSH_TLS_KEY: /certs/server-key.pem
      BOXPUSH_TLS_CLIENT_CA: /certs/ca.pem
    volumes:
      - "${CERTS:-./certs}/server.pem:/certs/server.pem:ro"
      - "${CERTS:-./certs}/server-key.pem:/certs/server-key.pem:ro"
      - "${CERTS:-./certs}/ca.pem:/certs/ca.pem:ro"
    healthcheck:
      test: ["CMD", "/boxpush", "health", "--addr", "https://localhost:50051", "--tls-ca", "/certs/ca.pem"]
  actor:
    command: ["actor", "--learner", "https://learner:50051", "--id-from-host"]
    environment:
      BOXPUSH_TLS_CA: /certs/ca.pem
      BOXPUSH_TLS_CERT: /certs/actor.pem
      BOXPUSH_TLS_KEY: /certs/actor-key.pem
    volumes:
      - "${CERTS:-./certs}/ca.pem:/certs/ca.pem:ro"
      - "${CERTS:-./certs}/actor.pem:/certs/actor.pem:ro"
      - "${CERTS:-./certs}/actor-key.pem:/certs/actor-key.pem:ro"
