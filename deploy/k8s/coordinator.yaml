# bpicert coordinator: the job queue; exactly one replica owns the SQLite ledger.
apiVersion: v1
kind: Service
metadata:
  name: bpicert-coordinator
  labels:
    app.kubernetes.io/name: bpicert-coordinator
spec:
  # headless: the StatefulSet's stable identity; nothing dials it (all traffic is over Zenoh)
  clusterIP: None
  selector:
    app.kubernetes.io/name: bpicert-coordinator
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: bpicert-coordinator
  labels:
    app.kubernetes.io/name: bpicert-coordinator
spec:
  serviceName: bpicert-coordinator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: bpicert-coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpicert-coordinator
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: coordinator
          image: bpicert:0.1.0
          args:
            - coordinator
            - --state
            - /var/lib/bpicert/ledger
            - --connect
            - tls/bpicert-router:7447
            - --config
            - /etc/bpicert/zenoh/client-service.json5
            - --namespace
            - default
          volumeMounts:
            - name: ledger
              mountPath: /var/lib/bpicert/ledger
            - name: etc-bpicert
              mountPath: /etc/bpicert
              readOnly: true
          resources:
            requests: { cpu: 250m, memory: 256Mi }
      volumes:
        - name: etc-bpicert
          secret:
            secretName: bpicert-service
            defaultMode: 0440
            items:
              - { key: client-service.json5, path: zenoh/client-service.json5 }
              - { key: ca.pem, path: tls/ca.pem }
              - { key: service.pem, path: tls/service.pem }
              - { key: service.key, path: tls/service.key }
  volumeClaimTemplates:
    - metadata:
        name: ledger
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
