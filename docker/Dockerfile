# The planner image: the ippc package and its console script. Build from the repository root:
#   docker build -f docker/Dockerfile -t ippc-planner .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/ippc
COPY pyproject.toml README.md ./
COPY planner ./planner
COPY server ./server
COPY client ./client
COPY rddl_domains ./rddl_domains
RUN pip install . && useradd --create-home --uid 1000 ippc && mkdir /results && chown ippc /results
COPY docker/planner.json5 /etc/ippc/planner.json5

USER ippc
WORKDIR /home/ippc
ENTRYPOINT ["ippc"]
# A daemon in client mode, connected to the router named in /etc/ippc/planner.json5.
CMD ["serve", "--config", "/etc/ippc/planner.json5"]
