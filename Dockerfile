# One image for every rig process (docker-compose.yml, written by `rig compose`, picks the command).
FROM python:3.11-slim
WORKDIR /rig
COPY pyproject.toml README.md ./
COPY rigcore rigcore
COPY services services
COPY drivers drivers
COPY rig_config rig_config
COPY scenarios scenarios
# numba's cache of the compiled loop is written beside the code on first import: warmed here, as root,
# then the checkout belongs to the unprivileged user the containers run as (uid 1000, as in compose)
RUN pip install --no-cache-dir -e . && python -c "import rigcore.sim, rigcore.cascade" \
    && useradd --uid 1000 --user-group --no-create-home --home-dir /rig rig \
    && mkdir -p /rig/runs && chown -R rig:rig /rig
USER rig
ENV OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1
