# promtool unit tests of deploy/prometheus/drsc.rules.yml, on series shaped like drsc's /metrics
# (names from the serving contract). Rates are extrapolated floats: values are rounded to 1e-6. Run by deploy/check/check.py: promtool test rules FILE.
rule_files:
  - ../prometheus/drsc.rules.yml

evaluation_interval: 15s

tests:
  - interval: 15s
    input_series:
      # Per 15 s: 15 dequeued requests that waited 1.5 s in total -> 0.1 s per request.
      - series: 'drsc_queue_wait_seconds_sum{job="drsc", instance="a:8080"}'
        values: '0+1.5x40'
      - series: 'drsc_queue_wait_seconds_count{job="drsc", instance="a:8080"}'
        values: '0+15x40'
      # An idle replica: 0, not NaN.
      - series: 'drsc_queue_wait_seconds_sum{job="drsc", instance="b:8080"}'
        values: '0x40'
      - series: 'drsc_queue_wait_seconds_count{job="drsc", instance="b:8080"}'
        values: '0x40'
      # 60 requests per 15 s: 30 within 0.1 s, 24 in (0.1, 0.5], 6 in (0.5, 1].
      - series: 'drsc_http_request_duration_seconds_bucket{job="drsc", route="/v1/correct", status="200", le="0.1"}'
        values: '0+30x40'
      - series: 'drsc_http_request_duration_seconds_bucket{job="drsc", route="/v1/correct", status="200", le="0.5"}'
        values: '0+54x40'
      - series: 'drsc_http_request_duration_seconds_bucket{job="drsc", route="/v1/correct", status="200", le="1"}'
        values: '0+60x40'
      - series: 'drsc_http_request_duration_seconds_bucket{job="drsc", route="/v1/correct", status="200", le="+Inf"}'
        values: '0+60x40'
      - series: 'drsc_gs_frames_total{job="drsc", instance="a:8080"}'
        values: '0+135x40'
      - series: 'drsc_gs_frames_total{job="drsc", instance="b:8080"}'
        values: '0+0x40'
      # Batches of 3 on average: 5 batches holding 15 calls per 15 s.
      - series: 'drsc_batch_size_sum{job="drsc", instance="a:8080"}'
        values: '0+15x40'
      - series: 'drsc_batch_size_count{job="drsc", instance="a:8080"}'
        values: '0+5x40'
      - series: 'drsc_ready{job="drsc", instance="a:8080"}'
        values: '1x40'
      - series: 'drsc_ready{job="drsc", instance="b:8080"}'
        values: '0x40'
      - series: 'drsc_worker_restarts_total{job="drsc", instance="a:8080"}'
        values: '0x20 1x20'
      - series: 'drsc_http_requests_total{job="drsc", route="/v1/correct", status="429", instance="a:8080"}'
        values: '0+3x40'
    promql_expr_test:
      - expr: round(drsc:queue_wait_seconds_per_request:rate1m, 0.000001)
        eval_time: 5m
        exp_samples:
          - labels: '{job="drsc", instance="a:8080"}'
            value: 0.1
          - labels: '{job="drsc", instance="b:8080"}'
            value: 0
      - expr: round(drsc:http_request_duration_seconds:p50_5m, 0.000001)
        eval_time: 8m
        exp_samples:
          - labels: '{job="drsc", route="/v1/correct"}'
            value: 0.1
      - expr: round(drsc:http_request_duration_seconds:p95_5m, 0.000001)
        eval_time: 8m
        exp_samples:
          - labels: '{job="drsc", route="/v1/correct"}'
            value: 0.75
      - expr: round(drsc:http_request_duration_seconds:p99_5m, 0.000001)
        eval_time: 8m
        exp_samples:
          - labels: '{job="drsc", route="/v1/correct"}'
            value: 0.95
      - expr: round(drsc:gs_frames:rate1m, 0.000001)
        eval_time: 5m
        exp_samples:
          - labels: '{job="drsc"}'
            value: 9
      - expr: round(drsc:batch_size:mean5m, 0.000001)
        eval_time: 8m
        exp_samples:
          - labels: '{job="drsc"}'
            value: 3
    alert_rule_test:
      - alertname: DrscNotReady
        eval_time: 5m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: drsc
              instance: "b:8080"
            exp_annotations:
              summary: "drsc b:8080 has not been ready for 2 minutes"
      - alertname: DrscWorkerRestarts
        eval_time: 4m
        exp_alerts: []
      - alertname: DrscWorkerRestarts
        eval_time: 6m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: drsc
              instance: "a:8080"
            exp_annotations:
              summary: "drsc a:8080 rebuilt a model worker (e.g. CUDA out of memory)"
      - alertname: DrscQueueWaitHigh
        eval_time: 9m
        exp_alerts: []
      - alertname: DrscOverloaded
        eval_time: 9m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: drsc
            exp_annotations:
              summary: "drsc refuses requests (429: queue full) — scale out or raise DRSC_QUEUE_CAPACITY"
