# Strategic-merge patch of the base learner: one GPU, the CUDA image (built with
# --build-arg TORCH_INDEX=.../cu128, see deploy/Dockerfile), --device cuda, and a toleration for
# the nvidia.com/gpu taint that GPU node pools usually carry. args replaces the base list whole:
# it is the base's args plus "--device cuda" (tests/test_deploy.py checks that they stay in step).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
spec:
  template:
    spec:
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: learner
          image: bicnet:cuda
          args: ["learner", "--scenario", "$(BICNET_SCENARIO)", "--model", "bicnet", "--total-steps", "10000000", "--device", "cuda"]
          resources:
            limits:
              nvidia.com/gpu: 1
