# Helm values for the prometheus-community/prometheus-adapter chart, serving the custom metric
# that the HPA's queue-wait-autoscaling component scales on (the pattern of Triton's chart:
# a per-pod queue time derived from the server's own Prometheus metrics):
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml
# Check:  kubectl get --raw \
#   "/apis/custom.metrics.k8s.io/v1beta1/namespaces/drsc/pods/*/drsc_queue_wait_seconds_per_request"
# Without Helm, `rules.custom` below is the adapter's own `rules:` configuration file.
prometheus:
  # Your Prometheus, which must scrape the drsc pods and label their series `namespace` and `pod`
  # (the community chart's kubernetes-pods job does, from the pod's prometheus.io annotations).
  url: http://prometheus-server.monitoring.svc
  port: 80

rules:
  default: false
  custom:
    # drsc_queue_wait_seconds is a histogram: _sum / _count over 1 minute is the mean wait of
    # the requests the pod dequeued (0 when it had none, never NaN).
    - seriesQuery: 'drsc_queue_wait_seconds_count{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace:
            resource: namespace
          pod:
            resource: pod
      name:
        matches: "^drsc_queue_wait_seconds_count$"
        as: "drsc_queue_wait_seconds_per_request"
      metricsQuery: |
        sum by (<<.GroupBy>>) (rate(drsc_queue_wait_seconds_sum{<<.LabelMatchers>>}[1m]))
        /
        clamp_min(sum by (<<.GroupBy>>) (rate(drsc_queue_wait_seconds_count{<<.LabelMatchers>>}[1m])), 1e-9)
