#!/usr/bin/env bash
# Images for a Docker host that reaches no image registry (docs/deploy.md, "No registry"):
#
#   bicnet-base:local   Debian bookworm (minbase) with its python3.11 in a venv that is first on PATH,
#                       so that `python` and `pip` are what deploy/Dockerfile expects of its base;
#   bicnet-redis:local  the same system with Debian's redis-server and redis-cli, for REDIS_IMAGE.
#
#   sudo deploy/local-images.sh [ROOTFS_DIR]     # then: BICNET_BASE_IMAGE=bicnet-base:local
#                                                #       REDIS_IMAGE=bicnet-redis:local docker compose ...
#
# debootstrap builds the system from a Debian mirror (DEBIAN_MIRROR), which is reachable where the
# registry is not. Where pip reaches the package index only through a proxy with its own certificate
# authority, PIP_CERT names that bundle: it is copied into the base image and pip is told to use it.
set -euo pipefail

root=${1:-$(mktemp -d)/rootfs}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
docker=${DOCKER:-docker}
started=$(date +%s)
say() { printf '[local-images %4ds] %s\n' $(($(date +%s) - started)) "$*"; }

for tool in debootstrap "$docker"; do
  command -v "$tool" >/dev/null || { echo "local-images: $tool not found (Debian: apt-get install debootstrap docker.io)" >&2; exit 2; }
done

if [ ! -x "$root/usr/bin/python3" ]; then
  say "debootstrap bookworm into $root (from $mirror)"
  mkdir -p "$root"
  debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates,redis-server \
    bookworm "$root" "$mirror" >"$root.log" 2>&1 || { tail -20 "$root.log" >&2; exit 1; }
fi

say "import the system as bicnet-debian:local"
tar -C "$root" -c . | "$docker" import - bicnet-debian:local >/dev/null

context=$(mktemp -d)
trap 'rm -rf "$context"' EXIT
cert_line=""
if [ -n "${PIP_CERT:-}" ] && [ -f "$PIP_CERT" ]; then
  cp "$PIP_CERT" "$context/pip-ca.crt"
  cert_line=$'COPY pip-ca.crt /etc/ssl/certs/pip-ca.crt\nENV PIP_CERT=/etc/ssl/certs/pip-ca.crt'
fi
cat >"$context/Dockerfile.base" <<EOF
FROM bicnet-debian:local
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:\$PATH
$cert_line
EOF
cat >"$context/Dockerfile.redis" <<'EOF'
FROM bicnet-debian:local
WORKDIR /data
CMD ["redis-server"]
EOF
say "build bicnet-base:local"
DOCKER_BUILDKIT=0 "$docker" build -q -t bicnet-base:local -f "$context/Dockerfile.base" "$context" >/dev/null
say "build bicnet-redis:local"
DOCKER_BUILDKIT=0 "$docker" build -q -t bicnet-redis:local -f "$context/Dockerfile.redis" "$context" >/dev/null
"$docker" run --rm bicnet-base:local python -c "import sys; print('bicnet-base:local: python', sys.version.split()[0])"
"$docker" run --rm bicnet-redis:local redis-server --version
say "done"
