# The `abs` binary in a slim image, run as a non-root user.
#   docker build -t abs .
#   docker run --rm -p 127.0.0.1:8080:8080 abs            # abs up: SQLite, local workers
# docker-compose.yml runs Postgres, two coordinators and scalable workers from this image.

FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin abs

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/abs --create-home abs
COPY --from=build /src/target/release/abs /usr/local/bin/abs
USER abs
WORKDIR /var/lib/abs
ENV ABS_DATA_DIR=/var/lib/abs/data
EXPOSE 8080 50051
ENTRYPOINT ["abs"]
CMD ["up", "--http", "0.0.0.0:8080", "--grpc", "0.0.0.0:50051"]
