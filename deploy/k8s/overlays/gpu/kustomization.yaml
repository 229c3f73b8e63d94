# drsc on NVIDIA GPU nodes, one GPU per pod:  kubectl apply -k deploy/k8s/overlays/gpu
# Needs the NVIDIA device plugin (or GPU Operator), which provides the nvidia.com/gpu resource.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: drsc

resources:
  - ../../base
  - namespace.yaml

components:
  - ../../components/api-keys
  - ../../components/queue-wait-autoscaling

images:
  - name: drsc
    newName: drsc
    newTag: cuda

configMapGenerator:
  - name: drsc-config
    behavior: merge
    literals:
      - DRSC_DEVICE=cuda
      # One worker (model replica) per GPU; batches of up to 8 network calls.
      - DRSC_WORKERS=1
      - DRSC_THREADS=2
      - DRSC_MAX_BATCH=8

patches:
  - path: deployment-gpu.yaml
  - path: hpa-gpu.yaml
