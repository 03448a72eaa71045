# bpicert on Kubernetes:  kubectl apply -k deploy/k8s
#
# The secrets are generated from the provisioned /etc/bpicert tree (deploy/README.md,
# "Credentials"), copied to deploy/k8s/etc-bpicert/ and never committed. Each role's pods get
# only their own role's secret. The router certificate must name "bpicert-router" (the
# Service's DNS name) and, for clients outside the cluster, the external name too.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: bpicert
resources:
  - router.yaml
  - coordinator.yaml
  - aggregator.yaml
  - worker.yaml
secretGenerator:
  - name: bpicert-router
    files:
      - etc-bpicert/zenoh/router-secure.json5
      - etc-bpicert/zenoh-users.txt
      - etc-bpicert/tls/ca.pem
      - etc-bpicert/tls/router.pem
      - etc-bpicert/tls/router.key
  - name: bpicert-service
    files:
      - etc-bpicert/zenoh/client-service.json5
      - etc-bpicert/tls/ca.pem
      - etc-bpicert/tls/service.pem
      - etc-bpicert/tls/service.key
  - name: bpicert-worker
    files:
      - etc-bpicert/zenoh/client-worker.json5
      - etc-bpicert/tls/ca.pem
      - etc-bpicert/tls/worker.pem
      - etc-bpicert/tls/worker.key
