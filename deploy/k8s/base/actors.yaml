# The actors: scale with `kubectl scale deployment/actors --replicas=K`. Each pod runs NUM_ACTORS
# actor processes (one core each, hence the CPU request) and reads the learner's run metadata from
# Redis, so scaling needs no other change.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actors
  labels:
    app.kubernetes.io/name: actors
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: actors
  template:
    metadata:
      labels:
        app.kubernetes.io/name: actors
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: actors
          image: bicnet
          args: ["actors"]
          envFrom:
            - configMapRef:
                name: bicnet-env
          env:
            - name: NUM_ACTORS
              value: "2"
            - name: OMP_NUM_THREADS
              value: "1"
          resources:
            requests:
              cpu: "2"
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
