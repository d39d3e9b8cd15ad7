#!/usr/bin/env bash
# The wheels the GPU device machine needs beside its image (Python 3.12, jax, torch, optax, safetensors, tqdm,
# opencv are there already): MuJoCo + MJX at the versions pip resolved for CI on 2026-12-14 (update them when
# CI resolves newer ones), mcap with its codecs (zstandard, lz4),
# and diffusers for the reference's DDIM scheduler. Downloads into .whl/ (git-ignored; carry it with the call).
#   bash benchmarks/fetch_device_wheels.sh
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
plat=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  plat+=(--platform "$p")
done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp "${plat[@]}" -d .whl \
  mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-studio-wasm==4.0.1 mujoco-mjx==3.17.0 \
  trimesh glfw pyopengl websockets mcap zstandard lz4 diffusers==0.31.0 importlib_metadata 2>&1 | grep -v WARNING || true
ls .whl
du -sh .whl
