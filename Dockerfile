# One image for every container of docker-compose.yml (`robograft compose ROBOT` writes it):
# the router and each service run this image's `robograft` with the command the compose file
# gives them. Build context: the repository (see .dockerignore).
FROM python:3.11-slim
# torch 2.13.0 pinned as in pyproject.toml; point pip at a CPU-only wheel index with
# `--build-arg PIP_EXTRA_INDEX_URL=...` to keep the image small.
ARG PIP_EXTRA_INDEX_URL=
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY userfile userfile
COPY bus_schema bus_schema
COPY sim sim
COPY learning learning
COPY services services
COPY robograft robograft
COPY experiments experiments
COPY bench bench
COPY stacks stacks
COPY models models
RUN pip install torch==2.13.0 && pip install -e .
# The router's port: other hosts' parts connect here (`robograft up ROBOT --connect tcp/HOST:7447`).
EXPOSE 7447
CMD ["robograft", "--help"]
