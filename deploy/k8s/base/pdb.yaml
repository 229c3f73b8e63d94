# Voluntary disruptions (node drains, upgrades) take one pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: drsc
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {}
