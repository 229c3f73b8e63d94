# Adds the queue-wait metric to the HPA. Needs Prometheus Adapter serving
# drsc_queue_wait_seconds_per_request (deploy/k8s/prometheus-adapter/values.yaml): without it the
# HPA reports the metric as unavailable and will not scale down. Remove this component from an
# overlay to scale on CPU alone.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

patches:
  - path: hpa-queue-wait.yaml
    target:
      group: autoscaling
      version: v2
      kind: HorizontalPodAutoscaler
      name: drsc
