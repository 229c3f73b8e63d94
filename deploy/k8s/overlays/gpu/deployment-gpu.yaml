apiVersion: apps/v1
kind: Deployment
metadata:
  name: drsc
spec:
  strategy:
    # A surge pod would wait for a free GPU: replace pods one at a time instead (the PDB and
    # minReplicas keep the others serving).
    rollingUpdate:
      maxSurge: 0
      maxUnavailable: 1
  template:
    spec:
      # Label set by GPU Feature Discovery (GPU Operator); adjust to your nodes' labels.
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: drsc
          # CUDA context creation and the warm-up take longer than on CPU.
          startupProbe:
            failureThreshold: 120
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
            limits:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
