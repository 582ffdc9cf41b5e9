# phytac-server image. Build from the repository root:
#   docker build -f deploy/Dockerfile -t phytac-server:0.1.0 .
#   podman build -f deploy/Dockerfile -t phytac-server:0.1.0 .   (no Docker engine)
# deploy/check builds it, runs it, probes it and loads it.
#
# Bases are pinned by version; pin them by digest too where your registry
# is reachable (`docker buildx imagetools inspect <image>`).
ARG RUST_IMAGE=docker.io/library/rust:1.95.0-bookworm
ARG RUNTIME_IMAGE=docker.io/library/debian:12.11-slim

FROM ${RUST_IMAGE} AS build
WORKDIR /src
# Manifests first: `cargo fetch` is a layer of its own, rebuilt only when
# Cargo.toml or Cargo.lock change.
COPY Cargo.toml Cargo.lock ./
# The wire crate whole: its build script and .proto files change with the
# API only.
COPY proto/ proto/
COPY image/Cargo.toml image/Cargo.toml
COPY geometry/Cargo.toml geometry/Cargo.toml
COPY dataset/Cargo.toml dataset/Cargo.toml
COPY models/Cargo.toml models/Cargo.toml
COPY train/Cargo.toml train/Cargo.toml
COPY server/Cargo.toml server/Cargo.toml
COPY client/Cargo.toml client/Cargo.toml
COPY tests/Cargo.toml tests/Cargo.toml
COPY deploy/stub-workspace.sh deploy/stub-workspace.sh
RUN sh deploy/stub-workspace.sh && cargo fetch --locked
# Then the dependencies compiled against stub crates: also a cached layer,
# rebuilt only with the manifests.
RUN cargo build --release --locked -p phytac-server && rm -rf target/release/.fingerprint/phytac-*
COPY . .
# The real sources are newer than the stubs' build outputs.
RUN find image geometry dataset models server -name '*.rs' -exec touch {} + \
    && cargo build --release --locked -p phytac-server \
    && strip target/release/phytac-server

FROM ${RUNTIME_IMAGE}
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin phytac
COPY --from=build /src/target/release/phytac-server /usr/local/bin/phytac-server
COPY --from=build /src/models/weights /opt/phytac/weights
USER 10001
ENV PHYTAC_LISTEN=0.0.0.0:50051 \
    PHYTAC_WEIGHTS_DIR=/opt/phytac/weights \
    PHYTAC_LOG=info \
    PHYTAC_LOG_FORMAT=json
EXPOSE 50051
# The probe is the binary itself: one grpc.health.v1 Check on loopback.
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 \
    CMD ["/usr/local/bin/phytac-server", "health", "--timeout-s", "3"]
# SIGTERM: reports NOT_SERVING, drains for PHYTAC_SHUTDOWN_GRACE_S, exits 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/phytac-server"]
