# Example: scraping drsc with the Prometheus Operator (kube-prometheus-stack) instead of the
# prometheus.io/* pod annotations. Series get `namespace` and `pod` labels, as the Prometheus
# Adapter rule expects. `kubectl apply -n drsc -f` it; your Prometheus may select PodMonitors by a
# label (e.g. release: kube-prometheus-stack): add it under metadata.labels.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: drsc
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: drsc
  podMetricsEndpoints:
    - port: http
      path: /metrics
      interval: 15s
