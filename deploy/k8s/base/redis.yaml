# Redis, the coordination plane: latest weights, actor registry, run metadata, episode stream. Its
# password comes from the bicnet-keys Secret, into a config file (not into argv).
# /data is an emptyDir: the RDB snapshot survives a container restart; a rescheduled pod starts
# empty and the learner publishes its metadata and weights again.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: redis
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        fsGroup: 999
      containers:
        - name: redis
          image: redis:7-alpine
          command: ["sh", "-c"]
          args:
            - >-
              printf 'requirepass %s\n' "$(cat /keys/redis_password)" > /tmp/redis.conf &&
              exec redis-server /tmp/redis.conf --save 60 1
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["sh", "-c", "REDISCLI_AUTH=\"$(cat /keys/redis_password)\" redis-cli ping | grep -q PONG"]
            periodSeconds: 5
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
          volumeMounts:
            - name: data
              mountPath: /data
            - name: keys
              mountPath: /keys
              readOnly: true
      volumes:
        - name: data
          emptyDir: {}
        - name: keys
          secret:
            secretName: bicnet-keys
            defaultMode: 0440  # owner root, group the pod's fsGroup: readable by the container's user
---
apiVersion: v1
kind: Service
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: redis
spec:
  selector:
    app.kubernetes.io/name: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
