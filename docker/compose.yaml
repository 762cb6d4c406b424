# Backend + four simulated sensors. Build from the repository root:
#   docker compose -f docker/compose.yaml up --build
# The admin token is shared through the environment; each sensor registers with its own token.
x-sensor: &sensor
  image: smartedge
  depends_on: [server]
  environment:
    SMARTEDGE_ADMIN_TOKEN: ${SMARTEDGE_ADMIN_TOKEN:-change-me-admin-token}
services:
  server:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: smartedge
    ports: ["8000:8000", "8080:8080"]
    environment:
      SMARTEDGE_ADMIN_TOKEN: ${SMARTEDGE_ADMIN_TOKEN:-change-me-admin-token}
      SMARTEDGE_AUTO_REGISTER: "false"
    volumes: ["smartedge-data:/data"]
  sensors:
    <<: *sensor
    # `smartedge demo --attach` registers the simulated sensors on an existing server and runs them.
    command: ["smartedge", "demo", "--attach", "http://server:8000", "--sensors", "4"]
volumes:
  smartedge-data: {}
