# A Zenoh router, two planner daemons and an evaluation client, all Zenoh clients of the router.
#   docker compose -f docker/compose.yaml up --build
# Results land in the named volume "results" (results.sqlite). See docker/README.md.
name: ippc

services:
  router:
    image: eclipse/zenoh:1.10.2          # the zenoh version of the eclipse-zenoh wheel in pyproject.toml
    init: true
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  planner:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ippc-planner:latest
    command: ["serve", "--config", "/etc/ippc/planner.json5"]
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
    command: ["evaluate", "--endpoint", "tcp/router:7447", "--agents", "vbp,noop", "--lookahead", "4,9",
              "--instances", "sysadmin:1-3", "--episodes", "30", "--workers", "4",
              "--db", "/results/results.sqlite", "--no-progress"]
    depends_on:
      - planner
    volumes:
      - results:/results

volumes:
  results:
