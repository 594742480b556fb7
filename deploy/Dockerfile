# The wynda service image, built from the repository root:
#   docker build -f deploy/Dockerfile -t wynda .
FROM python:3.11-slim

RUN useradd --system --create-home --home-dir /var/lib/wynda wynda
WORKDIR /opt/wynda
COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY service ./service
COPY client ./client
COPY wynda ./wynda
RUN pip install --no-cache-dir .

USER wynda
WORKDIR /var/lib/wynda
ENV NUMBA_CACHE_DIR=/var/lib/wynda/numba-cache
# The SQLite store; mount a volume here.
VOLUME ["/var/lib/wynda"]
# wynda serve stops cleanly (final checkpoint) on SIGINT.
STOPSIGNAL SIGINT
ENTRYPOINT ["wynda", "serve"]
CMD ["--config", "/etc/wynda/wynda.toml"]
