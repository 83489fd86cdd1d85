# One image for the api, worker and beat services of docker-compose.yml: the runtime
# dependencies (requirements.lock) and cogrl as a built wheel, run by a user without privileges.
# The test, lint and bench tools (requirements-dev.lock) stay out. BASE: another Python 3.11 image
# with `python` on its PATH (docs/benchmarks.md, "The image", built on a local one).
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
# Where the CPU build of torch comes from; PIP_FIND_LINKS: a folder or page of wheels besides.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG PIP_FIND_LINKS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python -m venv /opt/cogrl
COPY requirements.lock ./
# The CPU build of torch, pinned; the default index would pull a multi-GB CUDA build.
RUN /opt/cogrl/bin/pip install --extra-index-url "$TORCH_INDEX" -r requirements.lock
COPY pyproject.toml README.md ./
COPY app app
COPY learn learn
COPY worker worker
COPY client client
COPY sim sim
# Not editable: the packages (templates and migrations included) are copied into the venv.
RUN /opt/cogrl/bin/pip install --no-deps ./client . \
    && find /opt/cogrl -name __pycache__ -prune -exec rm -rf {} +

FROM ${BASE}
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PATH=/opt/cogrl/bin:$PATH \
    COGRL_DATA_DIR=/var/lib/cogrl
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/cogrl --create-home cogrl
COPY --from=build /opt/cogrl /opt/cogrl
USER cogrl
WORKDIR /var/lib/cogrl
EXPOSE 8000
# The API's liveness route; compose gives the worker and beat services their own check.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
CMD ["cogrl", "serve", "--host", "0.0.0.0"]
