apiVersion: apps/v1
kind: Deployment
metadata:
  name: drsc
spec:
  template:
    spec:
      containers:
        - name: drsc
          volumeMounts:
            - name: api-keys
              mountPath: /etc/drsc/api-keys
              readOnly: true
      volumes:
        - name: api-keys
          secret:
            secretName: drsc-api-keys
            defaultMode: 0440
