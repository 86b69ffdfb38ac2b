# The environment every bicnet container shares (envFrom): the endpoints, by Service name.
apiVersion: v1
kind: ConfigMap
metadata:
  name: bicnet-env
data:
  BICNET_SCENARIO: 5m_vs_5m
  BICNET_REDIS_URL: redis://redis:6379/0
  BICNET_REDIS_PASSWORD_FILE: /keys/redis_password  # the bicnet-keys Secret (`bicnet keys init`)
  BICNET_CURVE_DIR: /keys
  BICNET_REPLAY_INGEST: tcp://replay:5555
  BICNET_REPLAY_SAMPLE: tcp://replay:5556
  MLFLOW_TRACKING_URI: http://mlflow:5000
