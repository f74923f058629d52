# The evap-metafilter service: uvicorn service.app:app (REST on 8000, Zenoh peer on 7447).
#
#   docker build -t evap-metafilter .
#   python -m service.keys add plant-a --role writer --file secrets/keys.txt   # on the host
#   docker run --rm -p 127.0.0.1:8000:8000 -p 127.0.0.1:7447:7447 \
#       -v "$PWD/secrets:/run/evap:ro" -e EVAP_API_KEYS=/run/evap/keys.txt evap-metafilter
#
# Inside the container the service must bind 0.0.0.0 to be reachable through the published
# ports (the explicit setting SPEC 6 asks for); publish them on 127.0.0.1 as above to keep the
# host side on loopback. Requests through a published port do not come from the container's
# loopback, so without a keys file every request but /healthz and /readyz is refused (401,
# saying to set EVAP_API_KEYS; EVAP_ALLOW_ANONYMOUS=1 for a trial on your own machine).
# `docker kill --signal HUP <container>` re-reads the keys file (a revoked key stops working).
# Plants on Zenoh with users, access control and TLS (docs/deploying.md):
#   -e EVAP_ZENOH_MODE=router -e EVAP_ZENOH_USERS=/run/evap/zenoh-users.txt \
#   -e EVAP_ZENOH_LISTEN=tls/0.0.0.0:7447 -e EVAP_ZENOH_CONFIG=/run/evap/zenoh.json5
# Multicast scouting stays off. Without models/meta_filter.pt in the build context the
# service runs the EKF backends only (/readyz says so).
# For a smaller image, pass a CPU-only torch wheel index: --build-arg PIP_EXTRA_INDEX_URL=...
FROM python:3.11-slim

# gcc: CasADi jit-compiles the EKF step (without it the EKFs fall back to the slower VM).
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

ARG PIP_EXTRA_INDEX_URL=""
WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
COPY training ./training
RUN pip install --no-cache-dir .
COPY models ./models

RUN useradd --create-home evap
USER evap

ENV EVAP_MODEL=/app/models/meta_filter.pt \
    EVAP_ZENOH=on \
    EVAP_ZENOH_MODE=peer \
    EVAP_ZENOH_LISTEN=tcp/0.0.0.0:7447 \
    EVAP_ZENOH_MULTICAST=off \
    OMP_NUM_THREADS=1
EXPOSE 8000 7447
HEALTHCHECK --interval=30s --timeout=3s CMD python -c "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz')"
# --timeout-graceful-shutdown: open /sessions/{id}/events streams (a dashboard) end on stop.
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--no-access-log", \
     "--timeout-graceful-shutdown", "3"]
