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
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: drsc-models
            readOnly: true
