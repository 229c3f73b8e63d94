# Triton's pattern: a per-pod custom metric, the mean time a request waited in the queue over the
# last minute; scale out when the average over the pods exceeds 100 ms.
- op: add
  path: /spec/metrics/-
  value:
    type: Pods
    pods:
      metric:
        name: drsc_queue_wait_seconds_per_request
      target:
        type: AverageValue
        averageValue: 100m
