# The site's Zenoh router (bpicert router, secure config) and the Service every client dials.
apiVersion: v1
kind: Service
metadata:
  name: bpicert-router
  labels:
    app.kubernetes.io/name: bpicert-router
spec:
  selector:
    app.kubernetes.io/name: bpicert-router
  ports:
    - name: zenoh-tls
      port: 7447
      targetPort: 7447
      protocol: TCP
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpicert-router
  labels:
    app.kubernetes.io/name: bpicert-router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: bpicert-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpicert-router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: router
          image: bpicert:0.1.0
          args: ["router", "--config", "/etc/bpicert/zenoh/router-secure.json5"]
          ports:
            - containerPort: 7447
              name: zenoh-tls
          readinessProbe:
            tcpSocket:
              port: 7447
          volumeMounts:
            - name: etc-bpicert
              mountPath: /etc/bpicert
              readOnly: true
          resources:
            requests: { cpu: 250m, memory: 128Mi }
      volumes:
        - name: etc-bpicert
          secret:
            secretName: bpicert-router
            defaultMode: 0440
            items:
              - { key: router-secure.json5, path: zenoh/router-secure.json5 }
              - { key: zenoh-users.txt, path: zenoh-users.txt }
              - { key: ca.pem, path: tls/ca.pem }
              - { key: router.pem, path: tls/router.pem }
              - { key: router.key, path: tls/router.key }
