apiVersion: apps/v1
kind: Deployment
metadata:
  name: drsc
spec:
  # No `replicas`: the HorizontalPodAutoscaler (hpa.yaml) owns the count; `kubectl apply -k`
  # would otherwise reset it on every apply.
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels: {}
  template:
    metadata:
      annotations:
        # For Prometheus' annotation-based pod discovery (the prometheus community chart); with
        # the Prometheus Operator use a PodMonitor on port `http`, path /metrics instead.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Shutdown: the pod leaves the Service endpoints, preStop waits 5 s so that every proxy
      # has stopped sending it new requests, then SIGTERM: drsc stops accepting, finishes
      # in-flight work within DRSC_DRAIN_TIMEOUT (30 s, drsc.env) and closes WebSockets with
      # a close code. 5 + 30 + 10 s of margin = 45 s before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: drsc
      containers:
        - name: drsc
          image: drsc:cpu
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          envFrom:
            - configMapRef:
                name: drsc-config
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          # Model loading and warm-up may take a while: liveness only starts once this passes.
          startupProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Ready once every worker has loaded the model and run its warm-up. (A terminating pod
          # leaves the Service endpoints whatever it answers here; preStop covers the lag.)
          readinessProbe:
            httpGet:
              path: /v2/health/ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          # DRSC_WORKERS x DRSC_THREADS = 4 = the CPU limit (libtorch would otherwise size its
          # thread pools from the node's cores). requests == limits: Guaranteed QoS, no throttling
          # surprises.
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
