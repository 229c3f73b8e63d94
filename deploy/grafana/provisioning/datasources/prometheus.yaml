# Grafana data source for deploy/compose.yaml (the dashboard picks its data source by variable).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: drsc-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 5s
