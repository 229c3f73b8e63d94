# On GPU pods the queue wait is the signal that matters; CPU only catches pre/post-processing
# saturation. maxReplicas: at most the GPUs you have for drsc (one per pod).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drsc
spec:
  maxReplicas: 8
