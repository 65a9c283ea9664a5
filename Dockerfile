# One image for every testbed process; docker-compose.yml picks the command (mmt container ...).
# Build with the host's network (pip, apt): docker build --network host -t mmt-testbed:local .
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/app/.numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib \
    MPLBACKEND=Agg
# haproxy (Debian's): the round-robin front of the scaled tessellation service
RUN apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends haproxy \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
# the dependencies first, in their own layer: a source change does not reinstall them
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt && useradd --uid 1000 --create-home mmt
COPY README.md ./
COPY protocol protocol
COPY tessellator tessellator
COPY services services
COPY operator_client operator_client
COPY mmt mmt
RUN pip install --no-cache-dir --no-deps .
COPY scenes scenes
COPY docker/warm.py docker/
# compile and cache the numba kernels now (tessellator, remote site, haptic loop), not at every
# container start; any uid may read (and add to) the cache: compose runs as MMT_UID
RUN python docker/warm.py && mkdir -p /app/runs && chown mmt:mmt /app/runs \
    && chmod -R a+rwX /app/.numba-cache
COPY docker docker
USER mmt
EXPOSE 8000 5560 5561 5562 5570 5571 5572 5590 8080
CMD ["mmt", "--help"]
