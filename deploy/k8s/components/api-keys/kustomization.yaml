# Requires a bearer token on /v1/* (REST and the WebSocket upgrade): mounts the Secret
# `drsc-api-keys` read-only at /etc/drsc/api-keys and points DRSC_API_KEYS_FILE at its `tokens`
# key (one token per line). Create the Secret before applying:
#   kubectl -n drsc create secret generic drsc-api-keys --from-file=tokens=./tokens.txt
# Rotate by updating the Secret: the kubelet swaps the mounted file and drsc reloads it within
# seconds (it also reloads on SIGHUP); no restart. Health and metrics stay open for the probes
# and Prometheus. Both overlays include this component.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

configMapGenerator:
  - name: drsc-config
    behavior: merge
    literals:
      - DRSC_API_KEYS_FILE=/etc/drsc/api-keys/tokens

patches:
  - path: deployment-api-keys.yaml
