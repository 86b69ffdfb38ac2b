# The distributed actor-learner service on one Docker host (docs/deploy.md has the details).
#
#   docker compose up --build              # redis, mlflow, replay, learner, evaluator, actors
#   NUM_ACTORS=4 docker compose up         # 4 actor processes in the actors container
#   docker compose up --scale actors=3     # 3 actors containers, NUM_ACTORS processes each
#   BICNET_SCENARIO=3m_vs_1sz BICNET_MODEL=commnet docker compose up
#   docker compose -f docker-compose.yml -f deploy/compose.gpu.yml up   # the learner on a GPU
#
# The MLflow dashboard is at http://localhost:5000 (MLFLOW_PORT moves it; it listens on the host's
# loopback only unless MLFLOW_HOST_IP=0.0.0.0). The first start writes the deployment's secrets into
# the `keys` volume (`bicnet keys init`): CURVE keys for the replay server and its clients, and
# Redis's password; every later start keeps them. Every service reads its
# endpoints from the environment below; the commands are the ones tests/test_service_e2e.py runs,
# and tests/test_deploy.py checks them against `bicnet`'s own parser and this file against the
# compose-spec schema.
name: bicnet

# The endpoints every bicnet service shares: the containers reach each other by service name.
x-endpoints: &endpoints
  BICNET_SCENARIO: ${BICNET_SCENARIO:-5m_vs_5m}
  BICNET_REDIS_URL: redis://redis:6379/0
  BICNET_REDIS_PASSWORD_FILE: /keys/redis_password
  BICNET_CURVE_DIR: /keys
  BICNET_REPLAY_INGEST: tcp://replay:5555
  BICNET_REPLAY_SAMPLE: tcp://replay:5556
  MLFLOW_TRACKING_URI: http://mlflow:5000

# One image for every bicnet service, built once from deploy/Dockerfile, by the `keys` service (were
# each service to build it, `up` would build it six times at once).
x-bicnet: &bicnet
  image: bicnet:latest
  # tini as PID 1: forwards SIGTERM to bicnet and reaps the actors' child processes.
  init: true
  restart: unless-stopped

# The secrets every other service mounts read-only: made once, kept in the `keys` volume.
x-keys: &keys
  - keys:/keys:ro
x-keys-made: &keys-made
  keys:
    condition: service_completed_successfully

services:
  keys:
    <<: *bicnet
    build:
      context: .
      dockerfile: deploy/Dockerfile
      # Defaults for a machine with internet; deploy/smoke.sh shows a machine without a registry.
      args:
        BASE_IMAGE: ${BICNET_BASE_IMAGE:-python:3.11-slim}
        TORCH_FIND_LINKS: ${TORCH_FIND_LINKS:-}
    command: ["keys", "init", "/keys", "--exist-ok"]
    restart: "no"
    volumes:
      - keys:/keys

  redis:
    # Any image with redis-server, redis-cli and sh (deploy/smoke.sh builds one where none can be pulled).
    image: ${REDIS_IMAGE:-redis:7-alpine}
    # The password from the keys volume, in a config file (not in argv); an RDB snapshot at most a
    # minute old, so that the run metadata and the latest weights survive a restart of this container.
    entrypoint: ["sh", "-c"]
    command:
      - >-
        printf 'requirepass %s\n' "$$(cat /keys/redis_password)" > /tmp/redis.conf &&
        exec redis-server /tmp/redis.conf --save 60 1
    volumes:
      - redis:/data
      - keys:/keys:ro
    depends_on: *keys-made
    restart: unless-stopped
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$(cat /keys/redis_password)\" redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 20

  mlflow:
    <<: *bicnet
    entrypoint: ["mlflow"]
    # A database back end (SQLite on the mlflow volume) and artifacts served through the server,
    # so that the learner and the evaluator upload them over HTTP and need no shared volume.
    # MLflow 3 refuses Host headers it does not know: the other containers send "mlflow:5000".
    command:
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
      - ${MLFLOW_ALLOWED_HOSTS:-mlflow,mlflow:*,localhost,localhost:*,127.0.0.1,127.0.0.1:*}
    ports:
      - ${MLFLOW_HOST_IP:-127.0.0.1}:${MLFLOW_PORT:-5000}:5000
    volumes:
      - mlflow:/mlflow
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30
      start_period: 30s

  replay:
    <<: *bicnet
    # 100 000 transitions of 5m_vs_5m take about 0.9 GB (9.2 KB each), in memory and on disk.
    # Samples per inserted transition held at the serial trainer's ratio, as `bicnet up` does
    # (batch_size 32 x updates_per_step 4 / num_envs 8 of the default config), so that actors
    # never outrun the learner.
    command: ["replay", "--capacity", "${REPLAY_CAPACITY:-100000}", "--snapshot-every", "300",
              "--samples-per-insert", "${SAMPLES_PER_INSERT:-16}"]
    environment:
      <<: *endpoints
      BICNET_REPLAY_INGEST_BIND: tcp://*:5555
      BICNET_REPLAY_SAMPLE_BIND: tcp://*:5556
      BICNET_REPLAY_SNAPSHOT: /snapshots/replay.npz
    expose: ["5555", "5556"]
    volumes:
      - snapshots:/snapshots
      - keys:/keys:ro
    depends_on: *keys-made
    # SIGTERM writes the snapshot before the server exits: give a full buffer time to reach disk.
    stop_grace_period: 2m
    healthcheck:
      # The sample socket accepts TCP connections once the server is listening.
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 5556), 3).close()"]
      interval: 5s
      timeout: 5s
      retries: 30
      start_period: 60s

  learner:
    <<: *bicnet
    command:
      - learner
      - --scenario
      - ${BICNET_SCENARIO:-5m_vs_5m}
      - --model
      - ${BICNET_MODEL:-bicnet}
      - --total-steps
      - ${BICNET_TOTAL_STEPS:-1000000}
    environment:
      <<: *endpoints
      BICNET_RUN_DIR: /runs/learner
    volumes:
      - checkpoints:/runs
      - keys:/keys:ro
    depends_on:
      keys:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
      mlflow:
        condition: service_healthy
      replay:
        condition: service_healthy
    # SIGTERM writes a final checkpoint before the learner exits.
    stop_grace_period: 2m

  evaluator:
    <<: *bicnet
    command: ["evaluator"]
    environment: *endpoints
    volumes: *keys
    depends_on:
      keys:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
      mlflow:
        condition: service_healthy

  # No container_name and no host port, so that `docker compose up --scale actors=K` can start
  # K of these; each reads the learner's run metadata from Redis and waits for it.
  actors:
    <<: *bicnet
    command: ["actors"]
    environment:
      <<: *endpoints
      NUM_ACTORS: ${NUM_ACTORS:-2}
      # One torch thread per actor process: the actors share the container's cores.
      OMP_NUM_THREADS: "1"
    volumes: *keys
    depends_on:
      keys:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
      replay:
        condition: service_healthy

volumes:
  keys: {}
  checkpoints: {}
  snapshots: {}
  mlflow: {}
  redis: {}
