# REST and WebSocket on one port. A WebSocket (GET /v1/stream) is one long-lived TCP connection,
# balanced once when it opens: the whole session stays on the pod that took it, without any
# affinity setting. `sessionAffinity: None` keeps REST requests spread over all pods; see the
# README (Deploy) for ingress settings (timeouts) and what happens on scale-down.
apiVersion: v1
kind: Service
metadata:
  name: drsc
spec:
  type: ClusterIP
  sessionAffinity: None
  selector: {}
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
