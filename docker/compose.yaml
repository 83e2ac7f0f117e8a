# The certification service with a Dask cluster (one scheduler, two workers).
#   docker compose -f docker/compose.yaml up --build
# Scale the workers:  docker compose -f docker/compose.yaml up --scale worker=4
name: funnel-certify

x-image: &image
  image: funnel-certify:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  service:
    <<: *image
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports: ["8000:8000"]
    environment:
      CERTIFY_DATA_DIR: /data
      CERTIFY_SIGNING_KEY: /run/secrets/signing_key
      CERTIFY_DASK_SCHEDULER: tcp://scheduler:8786
      # process (default): jobs in the service's own process pool, their Monte-Carlo batches
      # on the cluster; dask: whole jobs as cluster tasks (the workers mount the data volume)
      CERTIFY_EXECUTOR: ${CERTIFY_EXECUTOR:-process}
      CERTIFY_API_TOKENS: ${CERTIFY_API_TOKENS:?set CERTIFY_API_TOKENS=submit:<token>,admin:<token>}
    secrets: [signing_key]
    volumes: ["certify-data:/data"]
    depends_on:
      scheduler: {condition: service_started}
    restart: unless-stopped

  scheduler:
    <<: *image
    entrypoint: ["dask", "scheduler"]
    command: ["--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    ports: ["127.0.0.1:8787:8787"]   # dashboard on loopback only
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), 3)"]
      interval: 15s
    restart: unless-stopped

  worker:
    <<: *image
    entrypoint: ["dask", "worker"]
    command: ["tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--memory-limit", "4GiB"]
    environment:
      CERTIFY_DATA_DIR: /data
      CERTIFY_SIGNING_KEY: /run/secrets/signing_key
      OMP_NUM_THREADS: "1"
      OPENBLAS_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    secrets: [signing_key]
    volumes: ["certify-data:/data"]   # for CERTIFY_EXECUTOR=dask: the job store and key
    depends_on:
      scheduler: {condition: service_started}
    deploy:
      replicas: 2
    healthcheck:
      disable: true
    restart: unless-stopped

secrets:
  signing_key:
    file: ./secrets/signing.pem   # create with: certify keygen --out docker/secrets/signing.pem

volumes:
  certify-data:
