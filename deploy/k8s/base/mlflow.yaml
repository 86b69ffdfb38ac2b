# The MLflow tracking server: SQLite and the artifacts on one volume, artifacts served through the
# server (the learner and the evaluator upload over HTTP). Recreate: SQLite has one writer.
# Dashboard: kubectl port-forward service/mlflow 5000:5000, then http://localhost:5000.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mlflow
  labels:
    app.kubernetes.io/name: mlflow
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mlflow
  labels:
    app.kubernetes.io/name: mlflow
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: mlflow
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mlflow
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: mlflow
          image: bicnet
          command: ["mlflow"]
          # MLflow 3 refuses Host headers it does not know: in-cluster clients send "mlflow:5000"
          # or the Service's full name, port-forwarding sends "localhost:5000".
          args:
            - server
            - --backend-store-uri
            - sqlite:////mlflow/mlflow.db
            - --artifacts-destination
            - /mlflow/artifacts
            - --host
            - 0.0.0.0
            - --port
            - "5000"
            - --workers
            - "2"
            - --allowed-hosts
            - mlflow,mlflow:*,mlflow.*,localhost,localhost:*,127.0.0.1,127.0.0.1:*
          ports:
            - name: http
              containerPort: 5000
          readinessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
          volumeMounts:
            - name: store
              mountPath: /mlflow
      volumes:
        - name: store
          persistentVolumeClaim:
            claimName: mlflow
---
apiVersion: v1
kind: Service
metadata:
  name: mlflow
  labels:
    app.kubernetes.io/name: mlflow
spec:
  selector:
    app.kubernetes.io/name: mlflow
  ports:
    - name: http
      port: 5000
      targetPort: http
