# The ROS 2 bridge. Build from the repository root: docker build -f services/ros2bridge/Dockerfile .
# It reads a robot's camera topics as rmw_zenoh publishes them (docs/ros2.md): no ROS
# installation, the CDR payloads are decoded by rosbags.
FROM python:3.11.15-slim-bookworm
WORKDIR /app
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_NO_CACHE_DIR=1
COPY services/ros2bridge/requirements.txt /app/requirements.txt
RUN pip install -r /app/requirements.txt
COPY fusemap /app/fusemap
COPY proto /app/proto
COPY services/__init__.py /app/services/__init__.py
COPY services/ros2bridge /app/services/ros2bridge
USER nobody
CMD ["python", "-m", "services.ros2bridge.main"]
