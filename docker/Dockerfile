# The atdn service image: Python 3.11, the CPU build of torch, the package with its bundled
# weights (models/weights/), a non-root user, and an entrypoint that migrates the database
# before it runs the command (`atdn serve` by default; `atdn worker` for the worker).
#
#   docker build -f docker/Dockerfile -t atdn .          (from the repository root)
#   docker compose -f docker/compose.yml up -d --build   (Postgres, the service, the worker)
#
# Build arguments, for builds without the public indexes:
#   PYTHON_IMAGE     the base of both stages (a Debian with python3 and python3-venv will do)
#   TORCH_INDEX_URL  where torch and torchvision come from (default: PyTorch's CPU wheels)
#   PIP_INDEX_URL    where everything else comes from (unset: PyPI)

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --------------------------------------------------------------------------- build
FROM ${PYTHON_IMAGE} AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_INDEX_URL
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/atdn/bin:$PATH
RUN python3 -m venv /opt/atdn
# torch first, from the CPU index: PyPI's Linux wheel is the CUDA build (gigabytes), and PyPI's
# torchvision is linked against that build (pyproject.toml's pins, torch 2.13 / torchvision 0.28)
RUN pip install --index-url "${TORCH_INDEX_URL}" torch==2.13.0 "torchvision==0.28.*"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY models models
COPY app app
COPY clients clients
COPY migrations migrations
# a regular (not editable) install: the weights are package data, so they land in site-packages
RUN pip install . \
 && python -c "from app.services.pipeline import DEFAULT_WEIGHTS_DIR as d; \
assert (d / 'vo.pt').is_file() and (d / 'mapper.pt').is_file(), f'no bundled weights in {d}'; print(d)"

# --------------------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE} AS runtime
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/atdn atdn \
 && mkdir -p /data \
 && chown atdn:atdn /data
COPY --from=build /opt/atdn /opt/atdn
COPY docker/entrypoint.sh /usr/local/bin/atdn-entrypoint
ENV PATH=/opt/atdn/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    ATDN_DATA_DIR=/data
USER atdn
WORKDIR /home/atdn
VOLUME ["/data"]
EXPOSE 8000
ENTRYPOINT ["atdn-entrypoint"]
CMD ["atdn", "serve", "--host", "0.0.0.0", "--port", "8000"]
