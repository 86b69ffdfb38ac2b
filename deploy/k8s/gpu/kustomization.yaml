# The base with the learner on a GPU node: kubectl apply -k deploy/k8s/gpu
# A separate overlay because a hard nvidia.com/gpu limit leaves the learner Pending on a cluster
# without GPU nodes (or without the NVIDIA device plugin); the base stays schedulable anywhere.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
patches:
  - path: learner-gpu.yaml
