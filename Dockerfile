# The image deploy/ runs: the light `must` (no libtorch; every command but train, expand,
# finetune and bench-model, on the CPU) on PATH with the shipped skill plugins beside it,
# and the repository's tasks/, models/ and deploy/ in /must, its working folder.
#   docker build -t must:latest .
#   docker run --rm must:latest must eval --task tasks/pick-n-pack.toml --policy model \
#       --model models/default --episodes-per-goal 10 --seed 1000

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY . .
# The same build as `bash scripts/demo.sh`: target/light/ holds must and the plugins.
RUN bash scripts/light-build.sh

FROM debian:bookworm-slim
# must links libc, libm and libgcc_s alone, all in the slim image. The plugins are found
# beside the binary, so both go to one folder.
COPY --from=build /src/target/light/must /src/target/light/libmust_skill_*.so /opt/must/bin/
ENV PATH=/opt/must/bin:$PATH
WORKDIR /must
COPY tasks/ tasks/
COPY models/ models/
COPY deploy/ deploy/
# An unprivileged user; the Kubernetes Jobs give its group the results volume (fsGroup).
RUN useradd --uid 10001 --user-group --no-create-home must && chown -R must:must /must
USER 10001:10001
CMD ["must", "--help"]
