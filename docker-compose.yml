# docker compose up: runs the main job in a container. The distributed services (redis, mlflow,
# replay, learner, actors) join this file with the distributed actor-learner issue.
services:
  bicnet:
    build:
      context: .
      dockerfile: deploy/Dockerfile
    command: ["up", "--out", "/runs/demo/demo.gif"]
    volumes:
      - runs:/runs
volumes:
  runs:
