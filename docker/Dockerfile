# smartedge backend and sensors: one image, the command picks the role.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY api api
COPY server server
COPY edge_client edge_client
COPY smartedge smartedge
COPY migrations migrations
COPY web web
COPY models models
# Editable: the sensor's ONNX models (models/) and the console (web/) are read from the source tree.
RUN pip install --no-cache-dir -e .
# The backend's numba kernels, compiled once into the image (the server would do it at start), for a
# generic CPU: numba ignores a cache built for another CPU model, and the image runs on other hosts.
ENV NUMBA_CPU_NAME=generic
RUN python -c "import server.fusion.pipeline, server.mapping.raytrace"
ENV SMARTEDGE_DATA_DIR=/data \
    SMARTEDGE_DASHBOARD_HOST=0.0.0.0
VOLUME /data
EXPOSE 8000 8080
CMD ["smartedge", "server", "--host", "0.0.0.0", "--port", "8000", "--dashboard-port", "8080"]
