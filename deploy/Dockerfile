# phytac-server image. Build from the repository root:
#   docker build -f deploy/Dockerfile -t phytac-server .
# (Without a Docker engine: `buildah bud -f deploy/Dockerfile -t phytac-server .`)
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p phytac-server

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 phytac
COPY --from=build /src/target/release/phytac-server /usr/local/bin/phytac-server
COPY --from=build /src/models/weights /opt/phytac/weights
USER 10001
ENV PHYTAC_LISTEN=0.0.0.0:50051 \
    PHYTAC_WEIGHTS_DIR=/opt/phytac/weights \
    PHYTAC_LOG=info
EXPOSE 50051
# SIGTERM: reports NOT_SERVING, drains for PHYTAC_SHUTDOWN_GRACE_S, exits 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/phytac-server"]
