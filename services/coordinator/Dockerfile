# The coordinator service. Build from the repository root: docker build -f services/coordinator/Dockerfile .
# It owns the jobs' SQLite file on /state/coordinator (the compose file mounts coordinator-state on /state).
FROM python:3.11.15-slim-bookworm
WORKDIR /app
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_NO_CACHE_DIR=1
COPY services/coordinator/requirements.txt /app/requirements.txt
RUN pip install -r /app/requirements.txt
COPY fusemap /app/fusemap
COPY proto /app/proto
COPY services/__init__.py /app/services/__init__.py
COPY services/coordinator /app/services/coordinator
RUN mkdir -p /state/coordinator && chown -R nobody /state
USER nobody
CMD ["python", "-m", "services.coordinator.main"]
