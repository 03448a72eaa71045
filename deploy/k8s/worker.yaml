# bpicert workers: stateless, scale freely (kubectl scale deployment/bpicert-worker --replicas=N).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpicert-worker
  labels:
    app.kubernetes.io/name: bpicert-worker
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: bpicert-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpicert-worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      # SIGTERM drains: the worker finishes or hands back its leases before exiting
      terminationGracePeriodSeconds: 120
      containers:
        - name: worker
          image: bpicert:0.1.0
          args:
            - worker
            - --concurrency
            - "1"
            - --connect
            - tls/bpicert-router:7447
            - --config
            - /etc/bpicert/zenoh/client-worker.json5
            - --namespace
            - default
          volumeMounts:
            - name: etc-bpicert
              mountPath: /etc/bpicert
              readOnly: true
          resources:
            requests: { cpu: "1", memory: 1Gi }
            limits: { cpu: "1", memory: 2Gi }
      volumes:
        - name: etc-bpicert
          secret:
            secretName: bpicert-worker
            defaultMode: 0440
            items:
              - { key: client-worker.json5, path: zenoh/client-worker.json5 }
              - { key: ca.pem, path: tls/ca.pem }
              - { key: worker.pem, path: tls/worker.pem }
              - { key: worker.key, path: tls/worker.key }
