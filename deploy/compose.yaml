# Two replicas of dbstereo-service behind nginx, the layout `make deploy-test` checks.
#   docker compose -f deploy/compose.yaml up -d --build      (or docker-compose, Debian's package)
#   curl -F left=@l.png -F right=@r.png http://127.0.0.1:8080/v1/disparity -o disp.png
# Host networking on loopback (Linux): replicas on 127.0.0.1:8001/8002, nginx on 127.0.0.1:8080,
# the addresses deploy/nginx.conf names. To publish beyond this machine, put nginx on a public
# address (its `listen`) and leave the replicas on loopback.
# No registry for base images? BASE_IMAGE=dbstereo-base:bookworm after deploy/base-image.sh.
# NGINX_IMAGE: any image with nginx >= 1.15.3 (upstream keepalive_timeout).
version: "3.8"

x-replica: &replica
  image: ${DBSTEREO_IMAGE:-dbstereo-service:latest}
  build:
    context: ..
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    network: host
  network_mode: host
  restart: unless-stopped
  read_only: true                    # the service writes nothing but /tmp
  tmpfs:
    - /tmp
  # > DBSTEREO_DRAIN_DELAY_S (2) + DBSTEREO_GRACEFUL_TIMEOUT_S (30): SIGKILL only if draining hangs.
  stop_grace_period: 40s
  cpus: 2                            # the service sizes its threads from this quota
  mem_limit: 4g                      # python -m bench.memory: peak 3365 MiB, a 1280x960 pair in each model at once

services:
  replica-1:
    <<: *replica
    environment:
      DBSTEREO_HOST: 127.0.0.1
      DBSTEREO_PORT: "8001"
  replica-2:
    <<: *replica
    environment:
      DBSTEREO_HOST: 127.0.0.1
      DBSTEREO_PORT: "8002"
  nginx:
    image: ${NGINX_IMAGE:-nginx:1.27-bookworm}
    network_mode: host
    restart: unless-stopped
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    command: ["nginx", "-g", "daemon off;", "-p", "/tmp/nginx", "-c", "/etc/nginx/nginx.conf"]
    tmpfs:
      - /tmp/nginx
    depends_on:
      - replica-1
      - replica-2
