# The project image: one formation process per container (a car, the recorder).
# Built locally by `docker compose build` (see docker-compose.yml); it is never pushed.
# The Zenoh router is the official eclipse/zenoh image, not this one.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

WORKDIR /app

# The package (pyproject.toml pins eclipse-zenoh to the minor the router image runs).
COPY pyproject.toml README.md ./
COPY agents ./agents
COPY bus ./bus
COPY formation ./formation
RUN python -m pip install . \
    && rm -rf build ./*.egg-info

# Scenario files, referred to as /app/scenarios/<file> by the compose services.
COPY scenarios ./scenarios

# Run as an unprivileged user; the recorder writes to /app/runs (a mounted volume).
RUN useradd --create-home --uid 1000 --user-group formation \
    && mkdir -p /app/runs \
    && chown formation:formation /app/runs
USER formation

ENTRYPOINT ["formation"]
CMD ["--help"]
