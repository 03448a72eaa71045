# bpicert on one Docker host, secure configs: router, coordinator, aggregator, N workers.
#
#   docker build -f deploy/docker/Dockerfile -t bpicert:0.1.0 .
#   deploy/compose/etc-bpicert/  <- the /etc/bpicert tree of deploy/README.md ("Credentials"):
#        zenoh/*.json5 (passwords filled in), tls/{ca,router,service,worker}.{pem,key},
#        zenoh-users.txt; the router certificate must name "router" (the service's DNS name)
#   docker compose -f deploy/compose/compose.yaml up -d --scale worker=4
#   docker compose -f deploy/compose/compose.yaml cp aggregator:/var/lib/bpicert/certificates .
#
# Each service mounts only its own role's files.
name: bpicert

x-image: &image
  image: bpicert:0.1.0
  restart: on-failure
  stop_signal: SIGTERM
  stop_grace_period: 60s

services:
  router:
    <<: *image
    command: ["router", "--config", "/etc/bpicert/zenoh/router-secure.json5"]
    ports:
      - "7447:7447"
    volumes:
      - ./etc-bpicert/zenoh/router-secure.json5:/etc/bpicert/zenoh/router-secure.json5:ro
      - ./etc-bpicert/zenoh-users.txt:/etc/bpicert/zenoh-users.txt:ro
      - ./etc-bpicert/tls/ca.pem:/etc/bpicert/tls/ca.pem:ro
      - ./etc-bpicert/tls/router.pem:/etc/bpicert/tls/router.pem:ro
      - ./etc-bpicert/tls/router.key:/etc/bpicert/tls/router.key:ro

  coordinator:
    <<: *image
    command:
      - coordinator
      - --state
      - /var/lib/bpicert/ledger
      - --connect
      - tls/router:7447
      - --config
      - /etc/bpicert/zenoh/client-service.json5
      - --namespace
      - default
    depends_on: [router]
    volumes:
      - ledger:/var/lib/bpicert/ledger
      - ./etc-bpicert/zenoh/client-service.json5:/etc/bpicert/zenoh/client-service.json5:ro
      - ./etc-bpicert/tls/ca.pem:/etc/bpicert/tls/ca.pem:ro
      - ./etc-bpicert/tls/service.pem:/etc/bpicert/tls/service.pem:ro
      - ./etc-bpicert/tls/service.key:/etc/bpicert/tls/service.key:ro

  aggregator:
    <<: *image
    command:
      - aggregator
      - --out
      - /var/lib/bpicert/certificates
      - --connect
      - tls/router:7447
      - --config
      - /etc/bpicert/zenoh/client-service.json5
      - --namespace
      - default
    depends_on: [router]
    volumes:
      - certificates:/var/lib/bpicert/certificates
      - ./etc-bpicert/zenoh/client-service.json5:/etc/bpicert/zenoh/client-service.json5:ro
      - ./etc-bpicert/tls/ca.pem:/etc/bpicert/tls/ca.pem:ro
      - ./etc-bpicert/tls/service.pem:/etc/bpicert/tls/service.pem:ro
      - ./etc-bpicert/tls/service.key:/etc/bpicert/tls/service.key:ro

  worker:
    <<: *image
    # stateless: scale with --scale worker=N, or set replicas here
    restart: always
    command:
      - worker
      - --concurrency
      - "1"
      - --connect
      - tls/router:7447
      - --config
      - /etc/bpicert/zenoh/client-worker.json5
      - --namespace
      - default
    depends_on: [router]
    deploy:
      replicas: 2
    volumes:
      - ./etc-bpicert/zenoh/client-worker.json5:/etc/bpicert/zenoh/client-worker.json5:ro
      - ./etc-bpicert/tls/ca.pem:/etc/bpicert/tls/ca.pem:ro
      - ./etc-bpicert/tls/worker.pem:/etc/bpicert/tls/worker.pem:ro
      - ./etc-bpicert/tls/worker.key:/etc/bpicert/tls/worker.key:ro

volumes:
  ledger:
  certificates:
