# ionspark nodes in one image: `docker run ionspark <subcommand> ...`.
# SocketCAN interfaces (vcan0, can0) live in the host kernel: run the containers in
# the host's network namespace (see compose.yaml) after bringing the interface up
# on the host.
FROM python:3.11-slim-bookworm

RUN apt-get update \
 && apt-get install -y --no-install-recommends can-utils iproute2 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/ionspark
COPY pyproject.toml README.md ./
COPY dbc ./dbc
COPY plant ./plant
COPY ecu ./ecu
COPY pc_host ./pc_host
COPY ionspark ./ionspark
RUN pip install --no-cache-dir . \
 # compile the numba kernels once, into the image
 && ionspark cycle --sa 20 --json > /dev/null

ENTRYPOINT ["ionspark"]
CMD ["run"]
