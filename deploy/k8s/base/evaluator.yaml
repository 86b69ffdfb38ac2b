# The evaluator: 100 greedy games against the built-in AI for each new weights version, results to
# Redis (the learner turns them into MLflow metrics), so that training never waits for evaluation.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: evaluator
  labels:
    app.kubernetes.io/name: evaluator
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: evaluator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: evaluator
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: evaluator
          image: bicnet
          args: ["evaluator"]
          envFrom:
            - configMapRef:
                name: bicnet-env
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
          volumeMounts:
            - name: keys
              mountPath: /keys
              readOnly: true
      volumes:
        - name: keys
          secret:
            secretName: bicnet-keys
            defaultMode: 0440  # owner root, group the pod's fsGroup: readable by the container's user
