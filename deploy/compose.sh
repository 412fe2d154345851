# Sourced by the compose scripts: `dc` runs Docker's compose v2 plugin where it exists, and
# the v1 `docker-compose` otherwise.
if docker compose version >/dev/null 2>&1; then
  dc_bin=(docker compose)
elif command -v docker-compose >/dev/null; then
  dc_bin=(docker-compose)
else
  echo "neither 'docker compose' nor 'docker-compose' is installed" >&2
  exit 1
fi
