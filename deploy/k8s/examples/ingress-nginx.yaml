# Example: drsc behind ingress-nginx (REST and WebSocket on one host). Not part of the overlays:
# copy it, set your host and TLS secret, and `kubectl apply -n drsc -f` it.
# - WebSocket: ingress-nginx upgrades the connection by itself; the timeouts below keep an idle
#   stream open up to an hour (drsc pings to keep it alive). Each stream stays on the pod that
#   accepted it; a new connection may land on any pod.
# - Uploads: proxy-body-size must be at least drsc's --max-body-mb.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: drsc
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: 64m
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-buffering: "off"
spec:
  ingressClassName: nginx
  tls:
    - hosts: [drsc.example.com]
      secretName: drsc-tls
  rules:
    - host: drsc.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: drsc
                port:
                  name: http
