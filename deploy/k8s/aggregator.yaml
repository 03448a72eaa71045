# bpicert aggregator: persists results and writes certificates; exactly one replica.
apiVersion: v1
kind: Service
metadata:
  name: bpicert-aggregator
  labels:
    app.kubernetes.io/name: bpicert-aggregator
spec:
  # headless: the StatefulSet's stable identity; nothing dials it (all traffic is over Zenoh)
  clusterIP: None
  selector:
    app.kubernetes.io/name: bpicert-aggregator
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: bpicert-aggregator
  labels:
    app.kubernetes.io/name: bpicert-aggregator
spec:
  serviceName: bpicert-aggregator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: bpicert-aggregator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpicert-aggregator
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: aggregator
          image: bpicert:0.1.0
          args:
            - aggregator
            - --out
            - /var/lib/bpicert/certificates
            - --connect
            - tls/bpicert-router:7447
            - --config
            - /etc/bpicert/zenoh/client-service.json5
            - --namespace
            - default
          volumeMounts:
            - name: certificates
              mountPath: /var/lib/bpicert/certificates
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
        name: certificates
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
