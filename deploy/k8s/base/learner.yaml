# The learner: trains from the replay server, publishes weights to Redis, logs to MLflow, and
# checkpoints to its volume (restarted, it resumes from the latest checkpoint and MLflow run).
# On CPU here; deploy/k8s/gpu/ adds the nvidia.com/gpu limit, a CUDA image and --device cuda.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: learner-checkpoints
  labels:
    app.kubernetes.io/name: learner
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: learner
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: learner
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      # SIGTERM writes a final checkpoint before the learner exits.
      terminationGracePeriodSeconds: 120
      containers:
        - name: learner
          image: bicnet
          # $(BICNET_SCENARIO) is expanded by Kubernetes from the ConfigMap.
          args: ["learner", "--scenario", "$(BICNET_SCENARIO)", "--model", "bicnet", "--total-steps", "10000000"]
          envFrom:
            - configMapRef:
                name: bicnet-env
          env:
            - name: BICNET_RUN_DIR
              value: /runs/learner
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - name: checkpoints
              mountPath: /runs
            - name: keys
              mountPath: /keys
              readOnly: true
      volumes:
        - name: checkpoints
          persistentVolumeClaim:
            claimName: learner-checkpoints
        - name: keys
          secret:
            secretName: bicnet-keys
            defaultMode: 0440  # owner root, group the pod's fsGroup: readable by the container's user
