# The api service. Build from the repository root: docker build -f services/api/Dockerfile .
# No open3d here: the source service renders scenes and reads sequences, the coordinator runs the jobs.
FROM python:3.11.15-slim-bookworm
WORKDIR /app
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_NO_CACHE_DIR=1
COPY services/api/requirements.txt /app/requirements.txt
RUN pip install -r /app/requirements.txt
COPY fusemap /app/fusemap
COPY proto /app/proto
COPY services/__init__.py /app/services/__init__.py
COPY services/api /app/services/api
# no state of its own: the coordinator keeps the jobs;
# /app/data: FUSEMAP_DATA_ROOT's default, which the API creates but no longer reads
RUN mkdir -p /app/data && chown -R nobody /app/data
USER nobody
EXPOSE 8000
CMD ["python", "-m", "services.api.main"]
