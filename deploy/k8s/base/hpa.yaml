# Scales on CPU; the queue-wait-autoscaling component adds the queue wait per request (custom
# metric served by Prometheus Adapter, deploy/k8s/prometheus-adapter/values.yaml).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drsc
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: drsc
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    # Slow scale-down: a removed pod closes its WebSocket sessions (clients reconnect).
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
