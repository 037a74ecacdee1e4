# One image for every Valun service; compose.yaml and `valun up --backend docker` pick
# the service by its command line. Build from the repository root:
#   docker build -f deploy/Dockerfile -t valun:latest .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MAVLINK20=1

# libglib2.0-0: OpenCV's headless wheel still links GLib
RUN apt-get update \
 && apt-get install -y --no-install-recommends libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

# torch first, from the CPU index: the same 2.13.0 the project is tested with, without
# the CUDA wheels (the land unit and the workstation run it on CPU)
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/valun
COPY pyproject.toml README.md ./
COPY shared/ shared/
COPY services/ services/
COPY simulators/ simulators/
COPY valun/ valun/
COPY deploy/ deploy/
COPY scenarios/ scenarios/
# editable: the scenarios, detector weights and web assets stay beside the code
RUN pip install -e .

RUN useradd --create-home --uid 1000 valun && mkdir -p /data && chown valun:valun /data
USER valun
VOLUME ["/data"]
EXPOSE 7447 8080 10110/udp
CMD ["valun", "--help"]
