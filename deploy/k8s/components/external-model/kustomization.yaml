# Serves another model than the one embedded in the image: mounts the PersistentVolumeClaim
# `drsc-models` (create it and copy your .safetensors files there) read-only at /models and
# points DRSC_MODEL at the file. Add to an overlay:
#   components:
#     - ../../components/external-model
# and change DRSC_MODEL below (or merge it in the overlay's configMapGenerator).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

configMapGenerator:
  - name: drsc-config
    behavior: merge
    literals:
      - DRSC_MODEL=/models/model.safetensors

patches:
  - path: deployment-model-volume.yaml
