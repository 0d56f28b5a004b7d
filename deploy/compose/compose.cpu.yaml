# CPU-only override of compose.yaml (no GPU reservation); build the CPU image with it:
#   VLA_CUDA=OFF docker compose -f compose.yaml -f compose.cpu.yaml up -d --build
services:
  vla-server:
    image: vla-server:${VLA_IMAGE_TAG:-cpu}
    deploy: !reset {}
