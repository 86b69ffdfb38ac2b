# The replay server: one pod (every actor and the learner talk to the one buffer) with its snapshot
# on a persistent volume, restored when the pod starts again. Recreate: the volume is ReadWriteOnce
# and two servers must never write one snapshot.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: replay-snapshots
  labels:
    app.kubernetes.io/name: replay
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: replay
  labels:
    app.kubernetes.io/name: replay
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: replay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: replay
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      # SIGTERM writes the snapshot before the server exits.
      terminationGracePeriodSeconds: 120
      containers:
        - name: replay
          image: bicnet
          # A 5m_vs_5m transition is about 9.2 KB (two 5 x 227 float32 observations): 500 000 of
          # them take 4.6 GB in memory and on disk, twice that while a snapshot replaces the last.
          # samples per insert: the serial trainer's ratio (32 x 4 / 8 transitions), as `bicnet up`
          args: ["replay", "--capacity", "500000", "--snapshot-every", "300", "--samples-per-insert", "16"]
          envFrom:
            - configMapRef:
                name: bicnet-env
          env:
            - name: BICNET_REPLAY_INGEST_BIND
              value: tcp://*:5555
            - name: BICNET_REPLAY_SAMPLE_BIND
              value: tcp://*:5556
            - name: BICNET_REPLAY_SNAPSHOT
              value: /snapshots/replay.npz
          ports:
            - name: ingest
              containerPort: 5555
            - name: sample
              containerPort: 5556
          readinessProbe:
            tcpSocket:
              port: sample
            periodSeconds: 5
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
          volumeMounts:
            - name: snapshots
              mountPath: /snapshots
            - name: keys
              mountPath: /keys
              readOnly: true
      volumes:
        - name: snapshots
          persistentVolumeClaim:
            claimName: replay-snapshots
        - name: keys
          secret:
            secretName: bicnet-keys
            defaultMode: 0440  # owner root, group the pod's fsGroup: readable by the container's user
---
apiVersion: v1
kind: Service
metadata:
  name: replay
  labels:
    app.kubernetes.io/name: replay
spec:
  selector:
    app.kubernetes.io/name: replay
  ports:
    - name: ingest
      port: 5555
      targetPort: ingest
    - name: sample
      port: 5556
      targetPort: sample
