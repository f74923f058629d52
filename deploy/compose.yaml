# One service process, its sessions on a named volume (docs/deploying.md, "Compose and systemd").
#
#   mkdir -p secrets && python -m service.keys add plant-a --role writer --file secrets/keys.txt
#   EVAP_UID=$(id -u) EVAP_GID=$(id -g) docker compose -f deploy/compose.yaml up -d --build
#   docker compose -f deploy/compose.yaml exec evap \
#       python -m service.state.backup backup --out /var/lib/evap/backup.sqlite
#
# Paths are relative to this file. The image's user gets the uid and gid of whoever made
# secrets/ (its files are 0600 in a 0700 folder); with the defaults (10001), chgrp 10001 and
# chmod g+rX secrets/ and its files instead. Ports are published on the host's loopback only.
name: evap
services:
  evap:
    image: evap-metafilter
    build:
      context: ..
      args:
        EVAP_UID: ${EVAP_UID:-10001}
        EVAP_GID: ${EVAP_GID:-10001}
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:7447:7447"
    volumes:
      - evap-state:/var/lib/evap
      - ../secrets:/run/evap:ro
    environment:
      EVAP_API_KEYS: /run/evap/keys.txt
    # SIGTERM drains and snapshots every session within EVAP_DRAIN_S (10 s)
    stop_grace_period: 20s
    restart: unless-stopped
volumes:
  evap-state:
