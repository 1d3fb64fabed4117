# Build the release binary, then run it on a slim base with the data directory as a volume.
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# The commit the binary names (`--version`, the start-up line, exports): `.git` is not sent
# to the build, so pass it: docker build --build-arg CLICKER_COMMIT=$(git rev-parse --short=12 HEAD) .
ARG CLICKER_COMMIT=unknown
COPY Cargo.toml Cargo.lock build.rs ./
COPY src ./src
COPY migrations ./migrations
COPY templates ./templates
COPY static ./static
RUN cargo build --release --locked --bin clicker

FROM debian:bookworm-slim
RUN useradd --system --create-home --home-dir /data clicker
COPY --from=build /src/target/release/clicker /usr/local/bin/clicker
USER clicker
WORKDIR /data
VOLUME /data
EXPOSE 3000
ENV CLICKER_DATA_DIR=/data \
    CLICKER_BIND=0.0.0.0:3000
CMD ["clicker", "serve"]
