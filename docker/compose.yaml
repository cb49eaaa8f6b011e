# A Zenoh router, two planner daemons and an evaluation client, all Zenoh clients of the router, over mTLS with
# access control (docker/router.json5). First make the certificates, then start:
#   docker/make-certs.sh && docker compose -f docker/compose.yaml up --build
# The router publishes no port: only the services of this file reach it. Results land in the named volume "results"
# (results.sqlite). See docker/README.md (threat model, publishing the router to other machines).
name: ippc

services:
  router:
    image: eclipse/zenoh:1.10.2          # the zenoh version of the eclipse-zenoh wheel in pyproject.toml
    init: true
    working_dir: /etc/zenoh
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./router.json5:/etc/zenoh/router.json5:ro
      - ./certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
      - ./certs/router.pem:/etc/zenoh/certs/router.pem:ro
      - ./certs/router.key:/etc/zenoh/certs/router.key:ro
    restart: unless-stopped

  planner:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ippc-planner:latest
    working_dir: /etc/ippc
    command: ["serve", "--config", "/etc/ippc/planner.json5"]
    volumes:
      - ./certs/ca.pem:/etc/ippc/certs/ca.pem:ro
      - ./certs/planner.pem:/etc/ippc/certs/planner.pem:ro
      - ./certs/planner.key:/etc/ippc/certs/planner.key:ro
    depends_on:
      - router
    deploy:
      replicas: 2
    stop_grace_period: 20s
    restart: unless-stopped

  evaluator:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ippc-planner:latest
    working_dir: /etc/ippc
    command: ["evaluate", "--endpoint", "tls/router:7447", "--zenoh-config", "/etc/ippc/evaluator.json5",
              "--agents", "vbp,noop", "--lookahead", "4,9", "--instances", "sysadmin:1-3", "--episodes", "30",
              "--workers", "4", "--db", "/results/results.sqlite", "--no-progress"]
    depends_on:
      - planner
    volumes:
      - results:/results
      - ./evaluator.json5:/etc/ippc/evaluator.json5:ro
      - ./certs/ca.pem:/etc/ippc/certs/ca.pem:ro
      - ./certs/evaluator.pem:/etc/ippc/certs/evaluator.pem:ro
      - ./certs/evaluator.key:/etc/ippc/certs/evaluator.key:ro

volumes:
  results:
