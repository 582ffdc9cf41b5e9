# Local run: docker compose -f deploy/compose.yaml up --build
# (podman-compose reads it too). The port is published on loopback only;
# set PHYTAC_PUBLISH=0.0.0.0 to expose it, with TLS or a token.
services:
  phytac-server:
    image: phytac-server:0.1.0
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    ports:
      - "${PHYTAC_PUBLISH:-127.0.0.1}:50051:50051"
    environment:
      PHYTAC_LOG: info
      PHYTAC_LOG_FORMAT: json
    read_only: true
    user: "10001"
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "/usr/local/bin/phytac-server", "health", "--timeout-s", "3"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s
    # Longer than PHYTAC_SHUTDOWN_GRACE_S (10 s), so streams drain.
    stop_grace_period: 20s
