# drsc on one host, with Prometheus and a provisioned Grafana dashboard:
#   docker compose -f deploy/compose.yaml up --build
#   drsc http://127.0.0.1:8080   Prometheus http://127.0.0.1:9090   Grafana http://127.0.0.1:3000
# GPU instead of CPU: add -f deploy/compose.gpu.yaml. Ports are published on 127.0.0.1 only;
# change the host part of `ports` to expose them.
name: drsc

services:
  drsc:
    image: ${DRSC_IMAGE:-drsc:cpu}
    build:
      context: ..
      dockerfile: deploy/Dockerfile.cpu
    environment:
      DRSC_LISTEN: 0.0.0.0:8080
      DRSC_DEVICE: ${DRSC_DEVICE:-cpu}
      DRSC_WORKERS: ${DRSC_WORKERS:-2}
      DRSC_THREADS: ${DRSC_THREADS:-2}
      DRSC_QUEUE_CAPACITY: ${DRSC_QUEUE_CAPACITY:-64}
      DRSC_MAX_BATCH: ${DRSC_MAX_BATCH:-4}
      DRSC_BATCH_DELAY_MS: ${DRSC_BATCH_DELAY_MS:-5}
      DRSC_REQUEST_TIMEOUT: ${DRSC_REQUEST_TIMEOUT:-60}
      DRSC_DRAIN_TIMEOUT: ${DRSC_DRAIN_TIMEOUT:-30}
      DRSC_LOG_FORMAT: json
      # Another model: mount it (see `volumes` below) and point DRSC_MODEL at it.
      # DRSC_MODEL: /models/my-model.safetensors
    # volumes:
    #   - ./models:/models:ro
    ports:
      - "127.0.0.1:${DRSC_PORT:-8080}:8080"
    healthcheck:
      test: ["CMD", "/usr/local/bin/drsc-healthcheck"]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    # SIGTERM, then up to DRSC_DRAIN_TIMEOUT for in-flight work, before SIGKILL.
    stop_signal: SIGTERM
    stop_grace_period: 40s
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.55.1
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
      - --web.enable-lifecycle
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      drsc:
        condition: service_started
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.3.1
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/drsc.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
