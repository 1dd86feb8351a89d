# syntax=docker/dockerfile:1
# The GORDON reward server: `gordon serve` over the bundled models/.
#   docker build -f docker/server.Dockerfile -t gordon-server .
#   docker run --rm -p 50051:50051 -p 9095:9095 gordon-server

# ---- builder ------------------------------------------------------------------------
# protoc comes from the protoc-bin-vendored crate, so no protobuf-compiler is installed.
FROM rust:1.95-slim-bookworm AS builder
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY core/ core/
COPY server/ server/
COPY proto/ proto/
COPY scripts/lib.sh scripts/build-server.sh scripts/
# Dependency caching with BuildKit cache mounts rather than cargo-chef: the build step
# stays the very script CI runs (scripts/build-server.sh -> setup_rust -> `cargo build
# --release --locked -p gordon`), with no second `cargo chef cook` command line that
# could drift from it, no cargo-chef to compile first, and the target/ cache also keeps
# the workspace crates' incremental artefacts. Trade-off: the cache lives in the builder,
# not in image layers, so a fresh CI runner starts cold unless it keeps its BuildKit
# state. The target/ mount is not part of the image, so the binary is copied out in the
# same step.
RUN --mount=type=cache,id=gordon-cargo-registry,target=/usr/local/cargo/registry \
    --mount=type=cache,id=gordon-cargo-git,target=/usr/local/cargo/git \
    --mount=type=cache,id=gordon-target,target=/src/target,sharing=locked \
    bash scripts/build-server.sh \
 && install -m 0755 target/release/gordon /usr/local/bin/gordon

# ---- runtime ------------------------------------------------------------------------
# The binary links only libc, libm and libgcc_s, all in bookworm-slim (same glibc as the
# builder). No HEALTHCHECK: the image has no gRPC probe, and fetching a prebuilt
# grpc_health_probe at build time is not something every build network allows; the
# server serves grpc.health.v1, so orchestrators with a native gRPC probe can use it.
FROM debian:bookworm-slim
RUN useradd --uid 10001 --user-group --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin gordon
COPY --from=builder /usr/local/bin/gordon /usr/local/bin/gordon
# Read-only for the server (owned by root); mount a volume over /models to serve others.
COPY models/ /models/
# The admin API stays on 127.0.0.1:50052 inside the container unless GORDON_ADMIN_LISTEN
# says otherwise (see docker/compose.admin.yaml); it needs GORDON_ADMIN_TOKEN (or
# --admin-token-file) to be useful.
ENV GORDON_MODELS_DIR=/models \
    GORDON_LISTEN=0.0.0.0:50051 \
    GORDON_METRICS_LISTEN=0.0.0.0:9095
# 50051 gRPC reward service, 50052 admin (loopback unless configured), 9095 metrics.
EXPOSE 50051 50052 9095
USER 10001:10001
ENTRYPOINT ["gordon"]
CMD ["serve"]
