# The distributed actor-learner service on a Kubernetes cluster, namespace-free:
#
#   kubectl apply -k deploy/k8s/base               # CPU everywhere (kubectl create namespace NS; -n NS to isolate)
#   kubectl apply -k deploy/k8s/gpu              # the same, with the learner on an nvidia.com/gpu node
#   kubectl scale deployment/actors --replicas=8
#
# First the deployment's secrets, once (CURVE keys of the replay server and its clients, Redis's password):
#
#   bicnet keys init keys/ && kubectl create secret generic bicnet-keys --from-file=keys/
#
# The image is built from deploy/Dockerfile and pushed where the cluster can pull it; name it here
# (`kustomize edit set image bicnet=registry.example/bicnet:TAG`) or in an overlay.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: bicnet
resources:
  - configmap.yaml
  - redis.yaml
  - mlflow.yaml
  - replay.yaml
  - learner.yaml
  - evaluator.yaml
  - actors.yaml
images:
  - name: bicnet
    newTag: latest
