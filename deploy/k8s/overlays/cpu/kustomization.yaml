# drsc on CPU nodes:  kubectl apply -k deploy/k8s/overlays/cpu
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
    newTag: cpu
