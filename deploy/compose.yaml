# Local run: docker compose -f deploy/compose.yaml up --build
services:
  phytac-server:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    ports:
      - "50051:50051"
    environment:
      PHYTAC_LOG: info
    stop_grace_period: 20s
