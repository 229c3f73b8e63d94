# drsc on Kubernetes, the part common to the cpu and gpu overlays (apply an overlay, not this).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/name: drsc
      app.kubernetes.io/component: server
    includeSelectors: true
    includeTemplates: true

resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml

# The server's configuration, one DRSC_* variable per `drsc serve` flag. A change rolls the pods
# (the generated name carries a hash of the content).
configMapGenerator:
  - name: drsc-config
    envs:
      - drsc.env
