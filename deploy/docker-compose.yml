# The distributed run on one Docker host:
#   docker compose -f deploy/docker-compose.yml up --build --scale sim_worker=8
# Grafana on http://localhost:3000 (dashboard "saavn"), Prometheus on http://localhost:9090.
# Remote workers on other machines join with --connect tcp/<this host>:7447 (docs/deploy.md).
# Settings come from the environment (or deploy/.env): SAAVN_RUN_ID, SAAVN_PRESET, SAAVN_VARIANT, SAAVN_STEPS, ...
# Offline build (local base image + wheelhouse): SAAVN_BASE_IMAGE, SAAVN_WHEELHOUSE (docs/deploy.md).
# Secure by default (docs/security.md): the one-shot `certs` service writes a throwaway CA and one certificate per
# role into the `certs` volume; every bus link is mutual TLS and the router enforces the access-control list.
# Plain TCP instead: add -f deploy/docker-compose.insecure.yml (each service logs one warning line).
# Grafana: no anonymous access; the admin password comes from SAAVN_GRAFANA_ADMIN_PASSWORD (required).
# Start-up order is by health, not luck: a client-mode zenoh session exits at once when the router is not there
# yet, so the learner waits for a healthy router, workers and the evaluator for a healthy learner.

x-saavn: &saavn
  image: saavn:cpu
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    args:
      BASE_IMAGE: ${SAAVN_BASE_IMAGE:-python:3.11-slim}
      WHEELHOUSE: ${SAAVN_WHEELHOUSE:-}
  # Restarted only after a crash (or an unreachable router at start): the learner exits 0 when it reaches
  # --steps, workers and the evaluator exit 0 when the learner says the run is done (--exit-when-done) or when
  # told to stop (Control `stop`), and that must stick. (`docker kill` is a manual stop: Docker restarts nothing.)
  restart: on-failure
  volumes:
    - data:/data
    - runs:/runs
    - certs:/certs:ro
  environment:
    SAAVN_RUN_ID: ${SAAVN_RUN_ID:-compose}
    # each service presents its role's certificate from here (router.crt, learner.crt, ...)
    SAAVN_CERTS: /certs

services:
  # One-shot: the run's CA and per-role certificates (kept across `up`s; `down -v` drops them). The router's
  # certificate names `router`, localhost and SAAVN_ROUTER_HOSTS (the names remote workers dial, comma list).
  certs:
    <<: *saavn
    restart: "no"
    volumes:
      - certs:/certs
    entrypoint: ["sh", "-c"]
    command: ["test -f /certs/ca.crt || saavn certs --out /certs --hosts \"router,${SAAVN_ROUTER_HOSTS:-}\""]

  router:
    <<: *saavn
    restart: unless-stopped   # stateless and always needed: clients reconnect after a restart
    depends_on:
      certs:
        condition: service_completed_successfully
    entrypoint: ["saavn"]
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--metrics-port", "9100", "--metrics-addr", "0.0.0.0"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 3s
      timeout: 5s
      retries: 20
    ports:
      # remote workers connect here; SAAVN_ROUTER_PUBLISH=127.0.0.1:7447 keeps it on this host
      - "${SAAVN_ROUTER_PUBLISH:-7447}:7447"

  # One-shot: generates the procedural data set into the shared volume (skipped if already there).
  data:
    <<: *saavn
    restart: "no"
    entrypoint: ["sh", "-c"]
    command: ["test -f /data/${SAAVN_PRESET:-tiny}/manifest.json || saavn data make --preset ${SAAVN_PRESET:-tiny} --out /data/${SAAVN_PRESET:-tiny}"]

  learner:
    <<: *saavn
    entrypoint: ["python", "-m", "services.learner"]
    command:
      - --connect=tcp/router:7447
      - --run-id=${SAAVN_RUN_ID:-compose}
      - --data-root=/data/${SAAVN_PRESET:-tiny}
      - --variant=${SAAVN_VARIANT:-saavn:PVC}
      - --steps=${SAAVN_STEPS:-1000000}
      - --out=/runs/${SAAVN_RUN_ID:-compose}
      - --metrics-port=9101
      - --metrics-addr=0.0.0.0  # scraped by the prometheus container (default: loopback only)
      - --set=dist.ckpt_every=${SAAVN_CKPT_EVERY:-20}
      - --set=dataset=${SAAVN_DATASET:-mp3d}        # the data root's dataset folder (mp3d | replica)
      - --set=missing_rirs=${SAAVN_MISSING_RIRS:-silence}   # error: a missing RIR file stops the run
      - --expect-workers=${SAAVN_WORKERS:-0}  # the --scale you run: SaavnWorkersBelowExpected fires below it
      - --resume
    stop_grace_period: 60s   # SIGTERM writes a checkpoint before exit
    # healthy = serving: the metrics port opens as the config and weights queryables are declared
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 9101), 2).close()"]
      interval: 3s
      timeout: 5s
      retries: 100
    depends_on:
      certs:
        condition: service_completed_successfully
      router:
        condition: service_healthy
      data:
        condition: service_completed_successfully

  # Stateless and scalable: no container_name, no host ports; each replica picks a unique worker id.
  sim_worker:
    <<: *saavn
    entrypoint: ["python", "-m", "services.sim_worker"]
    command:
      - --connect=tcp/router:7447
      - --run-id=${SAAVN_RUN_ID:-compose}
      - --data-root=/data/${SAAVN_PRESET:-tiny}
      - --num-envs=${SAAVN_ENVS_PER_WORKER:-4}
      - --metrics-port=9102
      - --metrics-addr=0.0.0.0  # scraped by the prometheus container (default: loopback only)
      - --exit-when-done
    # a quarter of the learner's CPU weight (default 1024) when they compete: the update is the throughput
    # ceiling; workers sample with what it leaves (saavn up does the same with niceness)
    cpu_shares: 256
    depends_on:
      learner:
        condition: service_healthy

  evaluator:
    <<: *saavn
    entrypoint: ["python", "-m", "services.evaluator"]
    command:
      - --connect=tcp/router:7447
      - --run-id=${SAAVN_RUN_ID:-compose}
      - --data-root=/data/${SAAVN_PRESET:-tiny}
      - --out=/runs/${SAAVN_RUN_ID:-compose}
      - --metrics-port=9103
      - --metrics-addr=0.0.0.0  # scraped by the prometheus container (default: loopback only)
      - --episodes=${SAAVN_EVAL_EPISODES:-50}
      - --every=${SAAVN_EVAL_EVERY:-1}
      - --exit-when-done
    cpu_shares: 256
    depends_on:
      learner:
        condition: service_healthy

  prometheus:
    image: prom/prometheus:v2.53.1
    restart: unless-stopped
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--storage.tsdb.retention.time=30d"]
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus:/prometheus
    ports:
      - "${SAAVN_PROMETHEUS_PUBLISH:-9090}:9090"
    depends_on:
      - alertmanager

  # Notifies someone of what alerts.yml fires: a webhook at SAAVN_ALERT_WEBHOOK_URL (empty: alerts are only listed
  # at http://localhost:9093); e-mail / Slack receivers: docs/monitoring.md. Offline: deploy/alertmanager/Dockerfile.
  alertmanager:
    image: prom/alertmanager:v0.27.0
    restart: unless-stopped
    entrypoint: ["/bin/sh", "/etc/alertmanager/start.sh"]
    environment:
      SAAVN_ALERT_WEBHOOK_URL: ${SAAVN_ALERT_WEBHOOK_URL:-}
    volumes:
      - ./alertmanager/alertmanager.yml:/etc/alertmanager/saavn.yml:ro
      - ./alertmanager/start.sh:/etc/alertmanager/start.sh:ro
      - alertmanager:/alertmanager
    ports:
      - "${SAAVN_ALERTMANAGER_PUBLISH:-9093}:9093"

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_SECURITY_ADMIN_USER: ${SAAVN_GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${SAAVN_GRAFANA_ADMIN_PASSWORD:?set SAAVN_GRAFANA_ADMIN_PASSWORD (Grafana admin password; e.g. in deploy/.env)}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/saavn.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana:/var/lib/grafana
    ports:
      - "${SAAVN_GRAFANA_PUBLISH:-3000}:3000"
    depends_on:
      - prometheus

volumes:
  data:
  runs:
  certs:
  prometheus:
  alertmanager:
  grafana:
