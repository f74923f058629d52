# Replicas behind a Zenoh router, sharing their sessions through Redis, HAProxy in front
# (docs/cluster.md; docs/deploying.md, "Compose and systemd").
#
#   mkdir -p secrets && python -m service.keys add plant-a --role writer --file secrets/keys.txt
#   EVAP_UID=$(id -u) EVAP_GID=$(id -g) docker compose -f deploy/compose.cluster.yaml up -d --build
#   curl -s localhost:8080/sessions -H "Authorization: Bearer $KEY"     # through HAProxy
#
# Plants connect to the router (tcp/127.0.0.1:7447 on the host) as Zenoh clients. Inside the
# compose network the router listens on every address (--allow-remote); for plants beyond this
# host give it users, access control and TLS in --config (docs/deploying.md). Every replica
# reads the same keys file. The replica ids r1..r3 are HAProxy's server names
# (deploy/haproxy.cfg): a fourth replica needs a server line there too.
name: evap-cluster

x-replica: &replica
  image: evap-metafilter
  volumes:
    - ../secrets:/run/evap:ro
  depends_on: [redis, router]
  # a SIGTERM hands the replica's sessions over to the others before it exits
  stop_grace_period: 30s
  restart: unless-stopped

x-replica-env: &replica-env
  EVAP_ZENOH_MODE: client
  EVAP_ZENOH_CONNECT: tcp/router:7447
  EVAP_ZENOH_LISTEN: ""
  EVAP_STATE: redis://redis:6379/0
  EVAP_API_KEYS: /run/evap/keys.txt

services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes", "--dir", "/data"]
    volumes:
      - redis-data:/data
    restart: unless-stopped
  router:
    image: evap-metafilter
    build:
      context: ..
      args:
        EVAP_UID: ${EVAP_UID:-10001}
        EVAP_GID: ${EVAP_GID:-10001}
    command: ["python", "-m", "service.router", "--listen", "tcp/0.0.0.0:7447", "--allow-remote"]
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped
  r1:
    <<: *replica
    environment:
      <<: *replica-env
      EVAP_REPLICA_ID: r1
  r2:
    <<: *replica
    environment:
      <<: *replica-env
      EVAP_REPLICA_ID: r2
  r3:
    <<: *replica
    environment:
      <<: *replica-env
      EVAP_REPLICA_ID: r3
  haproxy:
    image: haproxy:2.6
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
      - ./evap_owner.lua:/usr/local/etc/haproxy/evap_owner.lua:ro
    environment:
      EVAP_HAPROXY_BIND: 0.0.0.0:8080
      EVAP_HAPROXY_LUA: /usr/local/etc/haproxy/evap_owner.lua
      EVAP_REPLICA_1: r1:8000
      EVAP_REPLICA_2: r2:8000
      EVAP_REPLICA_3: r3:8000
    ports:
      - "127.0.0.1:8080:8080"
    depends_on: [r1, r2, r3]
    restart: unless-stopped

volumes:
  redis-data:
