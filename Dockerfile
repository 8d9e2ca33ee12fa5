# facestream server image: a release build of both binaries and the shipped models.
# Build: docker build -t facestream .   Run: docker run -p 50051:50051 -p 8080:8080 facestream
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p facestream-server -p facestream-client

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --no-create-home facestream
COPY --from=build /src/target/release/facestream-server /src/target/release/facestream-client /usr/local/bin/
COPY models /models
ENV FACESTREAM_MODELS=/models \
    FACESTREAM_LOG_FORMAT=json \
    FACESTREAM_GRPC_ADDR=0.0.0.0:50051 \
    FACESTREAM_HTTP_ADDR=0.0.0.0:8080
# glibc gives each thread that frees memory an arena of its own; with sessions moving
# between tokio and engine threads, each arena holds memory other threads freed
# (bench/memory.py measures the difference).
ENV MALLOC_ARENA_MAX=2
USER 10001
EXPOSE 50051 8080
ENTRYPOINT ["/usr/local/bin/facestream-server"]
