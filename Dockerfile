# The evap-metafilter service: uvicorn service.app:app (REST on 8000, Zenoh peer on 7447),
# its sessions kept on the volume /var/lib/evap (EVAP_STATE), run as the unprivileged user
# evap (uid and gid EVAP_UID, EVAP_GID: 10001 unless the build says otherwise).
#
#   docker build --build-arg EVAP_UID=$(id -u) --build-arg EVAP_GID=$(id -g) -t evap-metafilter .
#   python -m service.keys add plant-a --role writer --file secrets/keys.txt   # on the host
#   docker run --rm -p 127.0.0.1:8000:8000 -p 127.0.0.1:7447:7447 -v evap-state:/var/lib/evap \
#       -v "$PWD/secrets:/run/evap:ro" -e EVAP_API_KEYS=/run/evap/keys.txt evap-metafilter
#
# The keys file is made 0600 in a 0700 folder: built with your uid and gid as above, the
# container's user reads them as you do (else: chgrp 10001 and chmod g+rX them). The named
# volume keeps the sessions across --rm and upgrades (docs/deploying.md, the image).
# Inside the container the service must bind 0.0.0.0 to be reachable through the published
# ports (an explicit setting, docs/contract.md); publish them on 127.0.0.1 as above to keep
# the host side on loopback. Requests through a published port do not come from the
# container's loopback, so without a keys file every request but /healthz and /readyz is
# refused (401, saying to set EVAP_API_KEYS; EVAP_ALLOW_ANONYMOUS=1 for a trial on your own
# machine). `docker kill --signal HUP <container>` re-reads the keys file.
# Plants on Zenoh with users, access control and TLS (docs/deploying.md):
#   -e EVAP_ZENOH_MODE=router -e EVAP_ZENOH_USERS=/run/evap/zenoh-users.txt \
#   -e EVAP_ZENOH_LISTEN=tls/0.0.0.0:7447 -e EVAP_ZENOH_CONFIG=/run/evap/zenoh.json5
# Multicast scouting stays off. Without models/meta_filter.pt in the build context the
# service runs the EKF backends only (/readyz says so).
# BASE: any Debian-like image with Python 3.11+ and its venv module (python:3.11-slim; or a
# Debian bookworm base with python3-venv, e.g. made with debootstrap). A CPU-only torch
# wheel: --build-arg PIP_EXTRA_INDEX_URL=... or PIP_FIND_LINKS=<a folder of wheels>.
# tests/test_image.py runs this file's CMD with its ENV, as an unprivileged user, on a
# read-only copy of what it COPYs.
ARG BASE=python:3.11-slim
FROM ${BASE}

# gcc: CasADi jit-compiles the EKF step (without it the EKFs fall back to the slower VM).
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

ARG PIP_EXTRA_INDEX_URL=""
ARG PIP_FIND_LINKS=""
# pip trusts the system's certificate authorities (ca-certificates), where a site adds its own
ARG PIP_CERT=/etc/ssl/certs/ca-certificates.crt
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY plants ./plants
COPY filters ./filters
COPY training ./training
COPY service ./service
COPY clients ./clients
RUN python3 -m venv /opt/evap && /opt/evap/bin/pip install --no-cache-dir .
COPY models ./models

ARG EVAP_UID=10001
ARG EVAP_GID=10001
# The state (and the EKFs' compiled steps) on a volume the service's user owns; /app stays
# root's and read-only to the service.
RUN groupadd --gid "$EVAP_GID" evap \
    && useradd --uid "$EVAP_UID" --gid "$EVAP_GID" --home-dir /var/lib/evap --no-create-home \
       --shell /usr/sbin/nologin evap \
    && mkdir -p /var/lib/evap/cache && chown -R evap:evap /var/lib/evap && chmod 0700 /var/lib/evap
VOLUME /var/lib/evap
USER evap

ENV PATH=/opt/evap/bin:$PATH \
    HOME=/var/lib/evap \
    EVAP_STATE=sqlite:////var/lib/evap/state.sqlite \
    EVAP_JIT_CACHE=/var/lib/evap/cache \
    EVAP_MODEL=/app/models/meta_filter.pt \
    EVAP_ZENOH=on \
    EVAP_ZENOH_MODE=peer \
    EVAP_ZENOH_LISTEN=tcp/0.0.0.0:7447 \
    EVAP_ZENOH_MULTICAST=off \
    OMP_NUM_THREADS=1
EXPOSE 8000 7447
HEALTHCHECK --interval=30s --timeout=3s CMD python -c "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz')"
# --timeout-graceful-shutdown: open /sessions/{id}/events streams (a dashboard) end on stop.
# docker stop sends SIGTERM: the service drains and snapshots every session (EVAP_DRAIN_S,
# 10 s, within docker's default 10 s grace: give --stop-timeout 15 to be sure).
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--no-access-log", \
     "--timeout-graceful-shutdown", "3"]
