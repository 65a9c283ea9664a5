# One image for every testbed process; docker-compose.yml picks the command.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY tessellator tessellator
COPY services services
COPY operator_client operator_client
COPY mmt mmt
COPY scenes scenes
RUN pip install --no-cache-dir . && useradd --create-home mmt
USER mmt
# compile and cache the numba kernels at build time, not at the first request
RUN mmt tessellate --help > /dev/null && python -c "from tessellator import tessellate, sphere; tessellate(sphere(), 0.05)"
EXPOSE 8000
CMD ["mmt", "--help"]
