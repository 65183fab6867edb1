# pome in a container, with `pome` as the entrypoint.
#
#   docker build -t pome .                                  # CPU torch
#   docker build -t pome:cuda --build-arg TORCH=cu128 .     # CUDA 12.8 torch
#   docker run --rm -v "$PWD/runs:/work/runs" pome run --preset atari-nondecay --env Seaquest
#   docker run --rm --gpus all -v "$PWD/runs:/work/runs" pome:cuda run --preset atari-nondecay --env Seaquest
FROM python:3.11-slim

# Which torch build: "cpu", or a CUDA tag of the PyTorch wheel index such as "cu128".
ARG TORCH=cpu

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=egl

# EGL for MuJoCo's off-screen rendering (`pome eval --video` on a MuJoCo env), and a C++
# compiler for torch.compile's CPU kernels (`compile: auto` of the mujoco-* presets; without
# one they run eager: the update about twice as slow).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 g++ \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/pome
RUN pip install --index-url "https://download.pytorch.org/whl/${TORCH}" torch

COPY pyproject.toml README.md ./
COPY wrappers ./wrappers
COPY pome_cli ./pome_cli
COPY presets ./presets
RUN pip install ".[minatar,mujoco]"

WORKDIR /work
ENTRYPOINT ["pome"]
CMD ["--help"]
