# The learner on an NVIDIA GPU: an override of docker-compose.yml (needs the NVIDIA Container Toolkit).
#
#   docker compose -f docker-compose.yml -f deploy/compose.gpu.yml up --build
#
# Relative paths resolve from the first file's folder, the repository root. The learner gets its
# own image with CUDA torch (the others keep the small CPU one), one GPU and `--device cuda`.
# Its command is docker-compose.yml's learner command plus those two flags (tests/test_deploy.py
# checks that they stay in step).
services:
  learner:
    image: bicnet:cuda
    build:
      context: .
      dockerfile: deploy/Dockerfile
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cu128
    command:
      - learner
      - --scenario
      - ${BICNET_SCENARIO:-5m_vs_5m}
      - --model
      - ${BICNET_MODEL:-bicnet}
      - --total-steps
      - ${BICNET_TOTAL_STEPS:-1000000}
      - --device
      - cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
