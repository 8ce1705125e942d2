# Multi-stage build: a release build, then a slim runtime with the default weights.
#   docker build -t surgwam .
#   docker run --rm -p 8080:8080 surgwam
FROM rust:1-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock rustfmt.toml ./
COPY src ./src
COPY openapi.yaml ./
RUN cargo build --release --locked --bin surgwam

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends curl ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home /app surgwam
WORKDIR /app
COPY --from=build /src/target/release/surgwam /usr/local/bin/surgwam
COPY weights ./weights
COPY examples ./examples
USER surgwam
ENV SURGWAM_HOST=0.0.0.0 SURGWAM_PORT=8080 SURGWAM_WEIGHTS=/app/weights SURGWAM_LOG_FORMAT=json
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/health || exit 1
ENTRYPOINT ["surgwam"]
CMD ["serve"]
