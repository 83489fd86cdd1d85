# One image for the api, worker and beat services of docker-compose.yml.
FROM python:3.11-slim
WORKDIR /srv/cogrl
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
COPY requirements.lock pyproject.toml README.md ./
# The CPU build of torch, pinned; the default index would pull a multi-GB CUDA build.
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.lock
COPY app app
COPY learn learn
COPY worker worker
COPY cogrl cogrl
COPY sim sim
COPY migrations migrations
COPY alembic.ini ./
RUN pip install --no-cache-dir --no-deps -e .
EXPOSE 8000
CMD ["cogrl", "serve", "--host", "0.0.0.0"]
