# One image for every SpbTrack service; the service is chosen by the command, e.g.
#   docker run --rm spbtrack spbtrack track --config /etc/spbtrack/tracker.yaml
# Build:  docker build -t spbtrack .
#         docker build --build-arg INSTALL_TORCH=false -t spbtrack:slim .   (no learned detector backends)
FROM python:3.11-slim

# PyTorch is pinned and taken from its CPU-only wheel index: the default PyPI wheel bundles CUDA libraries
# (gigabytes) that a CPU deployment never uses. Point TORCH_INDEX_URL at a mirror of that index if needed.
ARG INSTALL_TORCH=true
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Keep glibc from mapping a fresh region for every frame-sized array and returning it at once: the decoder and
# detector allocate megabyte arrays per frame, and the page faults of fresh mappings cost the ingestor about an
# eighth of its decode time (QT128 pipeline 20x -> 24x real time on one core, see docs/ingestor.md).
ENV MALLOC_MMAP_THRESHOLD_=67108864 \
    MALLOC_TRIM_THRESHOLD_=268435456

# An unprivileged user with a fixed uid, so mounted key files can be granted to it (chown 10001).
RUN groupadd --system --gid 10001 spbtrack \
    && useradd --system --uid 10001 --gid spbtrack --home-dir /var/lib/spbtrack --shell /usr/sbin/nologin spbtrack \
    && mkdir -p /var/lib/spbtrack /etc/spbtrack /etc/spbtrack-tls \
    && chown spbtrack:spbtrack /var/lib/spbtrack

RUN if [ "$INSTALL_TORCH" = "true" ]; then \
        pip install --index-url "$TORCH_INDEX_URL" "torch==${TORCH_VERSION}"; \
    fi

WORKDIR /opt/spbtrack/src
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install . && cd / && rm -rf /opt/spbtrack/src

# State (counters, checkpoints, history) lives under the working directory: mount a volume here.
WORKDIR /var/lib/spbtrack
USER spbtrack:spbtrack
CMD ["spbtrack", "--help"]
