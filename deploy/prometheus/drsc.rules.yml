# Recording and alerting rules for drsc (loaded by deploy/compose.yaml's Prometheus; for
# kube-prometheus, wrap the groups in a PrometheusRule). Unit-tested by `make deploy-check`
# (deploy/check/prometheus-rules.test.yml).
groups:
  - name: drsc.recording
    rules:
      # Mean time a request waited in the queue before a worker took it (the HPA metric, see
      # deploy/k8s/prometheus-adapter/values.yaml).
      - record: drsc:queue_wait_seconds_per_request:rate1m
        expr: |
          sum by (job, instance) (rate(drsc_queue_wait_seconds_sum[1m]))
          /
          clamp_min(sum by (job, instance) (rate(drsc_queue_wait_seconds_count[1m])), 1e-9)
      - record: drsc:http_request_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, route, le) (rate(drsc_http_request_duration_seconds_bucket[5m])))
      - record: drsc:http_request_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (job, route, le) (rate(drsc_http_request_duration_seconds_bucket[5m])))
      - record: drsc:http_request_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, route, le) (rate(drsc_http_request_duration_seconds_bucket[5m])))
      - record: drsc:gs_frames:rate1m
        expr: sum by (job) (rate(drsc_gs_frames_total[1m]))
      - record: drsc:batch_size:mean5m
        expr: |
          sum by (job) (rate(drsc_batch_size_sum[5m]))
          /
          clamp_min(sum by (job) (rate(drsc_batch_size_count[5m])), 1e-9)

  - name: drsc.alerts
    rules:
      - alert: DrscNotReady
        expr: drsc_ready == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "drsc {{ $labels.instance }} has not been ready for 2 minutes"
      - alert: DrscWorkerRestarts
        expr: increase(drsc_worker_restarts_total[10m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "drsc {{ $labels.instance }} rebuilt a model worker (e.g. CUDA out of memory)"
      - alert: DrscQueueWaitHigh
        expr: drsc:queue_wait_seconds_per_request:rate1m > 0.5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "drsc {{ $labels.instance }}: requests wait {{ $value | humanizeDuration }} in the queue"
      - alert: DrscOverloaded
        expr: sum by (job) (rate(drsc_http_requests_total{status="429"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "drsc refuses requests (429: queue full) — scale out or raise DRSC_QUEUE_CAPACITY"
