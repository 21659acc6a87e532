# One image for every d2s2 service; the compose service picks the console script.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
# every package pyproject.toml installs (tests/test_deploy_files.py checks the two agree)
COPY bus_schema ./bus_schema
COPY devices ./devices
COPY geodesy ./geodesy
COPY services ./services
COPY simulator ./simulator
RUN pip install --no-cache-dir .
COPY config ./config
ENV D2S2_CONNECT=tcp/127.0.0.1:7447 PYTHONUNBUFFERED=1
# compose sends SIGTERM; every service ends cleanly on it.
STOPSIGNAL SIGTERM
CMD ["d2s2-router", "--help"]
