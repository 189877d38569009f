# pointsss services on one host: the bake service, two evaluation workers and
# a sample shot rendered through them, sharing one volume for clouds, tiles
# and frames (mounted at /data in every container, so paths agree).
#
#   POINTSSS_TOKEN=$(openssl rand -hex 16) docker compose -f docker/compose.yaml up --build
#
# The sample renders examples/sphere.usda into the volume's renders/sphere/
# and then prints its report. Add workers by copying evaluate-2.

name: pointsss

x-evaluate: &evaluate
  build:
    context: ..
    dockerfile: docker/Dockerfile.evaluate
  image: pointsss-evaluate
  environment:
    POINTSSS_TOKEN: ${POINTSSS_TOKEN:?set POINTSSS_TOKEN to a shared secret}
  volumes:
    - data:/data
  restart: unless-stopped

services:
  bake:
    build:
      context: ..
      dockerfile: docker/Dockerfile.bake
    image: pointsss-bake
    environment:
      POINTSSS_TOKEN: ${POINTSSS_TOKEN:?set POINTSSS_TOKEN to a shared secret}
    volumes:
      - data:/data
    restart: unless-stopped

  evaluate-1: *evaluate
  evaluate-2: *evaluate

  sample:
    image: pointsss-evaluate
    depends_on:
      bake: {condition: service_healthy}
      evaluate-1: {condition: service_healthy}
      evaluate-2: {condition: service_healthy}
    environment:
      POINTSSS_TOKEN: ${POINTSSS_TOKEN:?set POINTSSS_TOKEN to a shared secret}
    volumes:
      - data:/data
    healthcheck:
      disable: true
    entrypoint: ["pointsss", "render", "/opt/pointsss/examples/sphere.usda", "--frames", "1", "--tiles", "2x2",
                 "--out", "/data/renders/sphere", "--bake-service", "bake:50051",
                 "--workers", "evaluate-1:50052,evaluate-2:50052"]

  report:
    image: pointsss-evaluate
    depends_on:
      sample: {condition: service_completed_successfully}
    volumes:
      - data:/data
    healthcheck:
      disable: true
    entrypoint: ["pointsss", "report", "/data/renders/sphere", "--format", "md"]

volumes:
  data: {}
