#!/usr/bin/env bash
# The README's `docker compose up` for real, end to end, on this Docker host (not in CI: it needs a
# Docker engine). It builds the image, brings docker-compose.yml up for a short 3m_vs_1sz run with
# two actors containers, and checks, in turn:
#
#   1. every service is up (healthy where it has a health check; `keys` made the secrets and exited 0);
#   2. a win rate reaches MLflow (the evaluator's, through the MLflow server the host sees);
#   3. an actors container killed with SIGKILL is restarted by Docker and acts again;
#   4. `docker compose restart learner` resumes the learner from its checkpoint, in the same MLflow run;
#   5. `docker compose down -v` leaves no container, volume or network of the project behind.
#
#   deploy/smoke.sh                                  # a host that pulls python:3.11-slim and redis:7-alpine
#   sudo deploy/local-images.sh && \
#     BICNET_BASE_IMAGE=bicnet-base:local REDIS_IMAGE=bicnet-redis:local WHEELS_DIR=/opt/wheels deploy/smoke.sh
#
# WHEELS_DIR: a folder with the torch wheel, served to the build over HTTP (TORCH_FIND_LINKS).
# COMPOSE: the compose command (default `docker compose`, else `docker-compose`).
set -euo pipefail
cd "$(dirname "$0")/.."

export COMPOSE_PROJECT_NAME=${COMPOSE_PROJECT_NAME:-bicnet-smoke}
export BICNET_SCENARIO=3m_vs_1sz BICNET_TOTAL_STEPS=${SMOKE_STEPS:-1000000} NUM_ACTORS=1
export MLFLOW_PORT=${MLFLOW_PORT:-5055} MLFLOW_HOST_IP=127.0.0.1
export DOCKER_BUILDKIT=${DOCKER_BUILDKIT:-0}  # the classic builder: no frontend image to pull
project=$COMPOSE_PROJECT_NAME
timeout=${SMOKE_TIMEOUT:-600}

if [ -z "${COMPOSE:-}" ]; then
  if docker compose version >/dev/null 2>&1; then COMPOSE="docker compose"; else COMPOSE="docker-compose"; fi
fi
compose() { $COMPOSE "$@"; }

started=$(date +%s)
say() { printf '[smoke %4ds] %s\n' $(($(date +%s) - started)) "$*"; }
fail() { say "FAILED: $*"; compose ps -a || true; compose logs --tail 30 || true; exit 1; }
wait_for() {  # wait_for WHAT SECONDS COMMAND...: until COMMAND succeeds
  local what=$1 seconds=$2 deadline=$(($(date +%s) + $2))
  shift 2
  until "$@"; do
    [ "$(date +%s)" -lt "$deadline" ] || fail "$what: not within $seconds s"
    sleep 2
  done
}

server=""
cleanup() {
  [ -n "$server" ] && kill "$server" 2>/dev/null || true
  compose down -v --remove-orphans >/dev/null 2>&1 || true
}
trap cleanup EXIT

if [ -n "${WHEELS_DIR:-}" ]; then
  gateway=$(docker network inspect bridge -f '{{range .IPAM.Config}}{{.Gateway}}{{end}}')
  [ -n "$gateway" ] || gateway=$(ip -4 -o addr show docker0 | awk '{sub(/\/.*/, "", $4); print $4}')
  port=${WHEELS_PORT:-48765}  # fixed: the URL is a build argument, and a new one would void the build cache
  python3 -m http.server "$port" --bind "$gateway" --directory "$WHEELS_DIR" >/dev/null 2>&1 &
  server=$!
  export TORCH_FIND_LINKS="http://$gateway:$port/"
  say "serving $WHEELS_DIR to the build at $TORCH_FIND_LINKS"
fi

say "build the image (base ${BICNET_BASE_IMAGE:-python:3.11-slim})"
compose build >/tmp/"$project"-build.log 2>&1 || { tail -30 /tmp/"$project"-build.log; fail "the image did not build"; }
say "built bicnet:latest ($(docker image inspect bicnet:latest -f '{{.Size}}' | awk '{printf "%.0f MB", $1 / 1e6}'))"

say "up, with 2 actors containers"
compose up -d --scale actors=2 >/tmp/"$project"-up.log 2>&1 || { cat /tmp/"$project"-up.log; fail "compose up"; }

# ps as JSON lines: one object per container (Service, State, Health, ExitCode)
services_ok() {
  compose ps -a --format json | python3 -c '
import json, sys
rows = [json.loads(line) for line in sys.stdin if line.strip()]
rows = [r for row in rows for r in (row if isinstance(row, list) else [row])]
want = {"keys", "redis", "mlflow", "replay", "learner", "evaluator", "actors"}
seen = {r["Service"] for r in rows}
def ok(r):
    if r["Service"] == "keys":  # the one-shot service: made the secrets and exited
        return r["State"] == "exited" and r["ExitCode"] == 0
    return r["State"] == "running" and r.get("Health", "") in ("", "healthy")
bad = [r["Name"] for r in rows if not ok(r)]
actors = sum(r["Service"] == "actors" for r in rows)
sys.exit(0 if seen == want and not bad and actors == 2 else 1)'
}
wait_for "every service up and healthy" "$timeout" services_ok
say "every service up: $(compose ps --format '{{.Service}}' | sort | uniq -c | awk '{printf "%s %s, ", $2, $1}')keys exited 0"

mlflow() {  # mlflow PATH [JSON BODY]: a call of MLflow's REST API on the host's published port
  python3 - "$@" <<'EOF'
import json, sys, urllib.request
path, body = sys.argv[1], (sys.argv[2].encode() if len(sys.argv) > 2 else None)
request = urllib.request.Request(f"http://127.0.0.1:{__import__('os').environ['MLFLOW_PORT']}{path}", data=body,
                                 headers={"Content-Type": "application/json"})
print(json.dumps(json.load(urllib.request.urlopen(request, timeout=5))))
EOF
}
win_rate() {  # prints "RUN_ID WIN_RATE" of the learner's run once eval/win_rate is logged
  local runs
  runs=$(mlflow /api/2.0/mlflow/runs/search '{"experiment_ids": ["0", "1", "2"], "max_results": 10}' 2>/dev/null) || return 1
  python3 -c '
import json, sys
runs = json.loads(sys.argv[1]).get("runs", [])
for run in runs:
    metrics = {m["key"]: m["value"] for m in run["data"].get("metrics", [])}
    if "eval/win_rate" in metrics:
        print(run["info"]["run_id"], metrics["eval/win_rate"]); sys.exit(0)
sys.exit(1)' "$runs"
}
wait_for "a win rate in MLflow" "$timeout" win_rate
read -r run_id rate < <(win_rate)
say "eval/win_rate in MLflow run $run_id: $rate"

container=$(compose ps -q actors | head -1)
name=$(docker inspect -f '{{.Name}}' "$container" | tr -d /)
restarts=$(docker inspect -f '{{.RestartCount}}' "$container")
kill -9 "$(docker inspect -f '{{.State.Pid}}' "$container")"
say "killed $name (SIGKILL)"
came_back() {
  [ "$(docker inspect -f '{{.RestartCount}} {{.State.Running}}' "$container")" = "$((restarts + 1)) true" ] &&
    docker logs --since 60s "$container" 2>&1 | grep -q "acting with weights version"
}
wait_for "$name restarted and acting" 180 came_back
say "$name restarted by Docker (restart count $((restarts + 1))) and acting again"

say "docker compose restart learner"
compose restart learner >/dev/null 2>&1
resumed() { compose logs learner 2>&1 | grep -q "resumed run .* MLflow run $run_id"; }
wait_for "the learner resumed from its checkpoint" 300 resumed
say "learner resumed: $(compose logs learner 2>&1 | grep -o 'resumed run .*' | tail -1 | cut -c1-160)"

say "down -v"
compose down -v --remove-orphans >/dev/null 2>&1
left=$(docker ps -aq --filter "label=com.docker.compose.project=$project"; \
       docker volume ls -q --filter "label=com.docker.compose.project=$project"; \
       docker network ls -q --filter "label=com.docker.compose.project=$project")
[ -z "$left" ] || fail "left behind: $left"
say "nothing of $project left (containers, volumes, networks)"
say "PASSED"
