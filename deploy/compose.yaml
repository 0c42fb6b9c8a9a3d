# omm3d beyond one PC (docs/scale-out.md): a head's service instance, a processing-only instance, PostgreSQL as the
# shared job store, and a Dask cluster (scheduler, CPU workers, a GPU worker) that takes the processing steps.
# Written for `docker compose` / `podman compose`; NOT run here (no container engine on the development machines):
# treat it as the reference layout, check it on your engine before production.
#
# Secrets (create the files, mode 0600, outside version control):
#   secrets/pgpassword             the database password (libpq reads it through PGPASSFILE, never from the TOML)
#   secrets/pgpass                 "db:5432:omm3d:omm3d:<password>" for the instances
#   secrets/tls/ca.pem             your CA; dask-*.pem/key: certificates it signed for scheduler, workers, clients
#                                  (mounted read-only at /run/secrets/tls)
# Nothing here publishes 8786: the scheduler is reachable on the internal network only, and only over TLS
# (require-encryption), with client certificates: whoever can submit to a Dask scheduler runs code on its workers.

x-omm3d-image: &image
  image: omm3d:latest
  build: {context: .., dockerfile: deploy/Containerfile}

x-dask-tls: &dask-tls
  DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION: "True"
  DASK_DISTRIBUTED__COMM__TLS__CA_FILE: /run/secrets/tls/ca.pem
  DASK_DISTRIBUTED__COMM__TLS__SCHEDULER__CERT: /run/secrets/tls/dask-scheduler.pem
  DASK_DISTRIBUTED__COMM__TLS__SCHEDULER__KEY: /run/secrets/tls/dask-scheduler.key
  DASK_DISTRIBUTED__COMM__TLS__WORKER__CERT: /run/secrets/tls/dask-worker.pem
  DASK_DISTRIBUTED__COMM__TLS__WORKER__KEY: /run/secrets/tls/dask-worker.key
  DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT: /run/secrets/tls/dask-client.pem
  DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY: /run/secrets/tls/dask-client.key

x-dask-worker: &dask-worker
  <<: *image
  entrypoint: ["dask"]
  depends_on: [scheduler]
  networks: [cluster]
  environment:
    <<: *dask-tls
    # A worker that dies running a task is replaced; the task is rerun at most this often, then the job fails.
    DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "2"
    # deploy/dask/omm3d.yaml: without Dask's MALLOC_TRIM_THRESHOLD_, which made the processing ~5x slower.
    DASK_CONFIG: /etc/dask
  volumes:
    # The workers read the raw stacks and uploads by path from the instances' data directories, mounted at the
    # paths the instances use.
    - head-data:/data/head:ro
    - farm-data:/data/farm:ro
    - ./secrets/tls:/run/secrets/tls:ro
    - ./dask:/etc/dask:ro

services:
  db:
    image: postgres:16
    networks: [store]
    environment:
      POSTGRES_USER: omm3d
      POSTGRES_DB: omm3d
      POSTGRES_PASSWORD_FILE: /run/secrets/pgpassword
    secrets: [pgpassword]
    volumes: [db-data:/var/lib/postgresql/data]

  scheduler:
    <<: *image
    entrypoint: ["dask"]
    command: ["scheduler", "--protocol", "tls", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    networks: [cluster]
    environment:
      <<: *dask-tls
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "2"
    volumes: ["./secrets/tls:/run/secrets/tls:ro"]

  worker-cpu:
    <<: *dask-worker
    command: ["worker", "tls://scheduler:8786", "--nthreads", "1", "--no-dashboard"]
    deploy: {replicas: 2}

  worker-gpu:
    <<: *dask-worker
    # Takes the steps tagged resources={"GPU": 1} (AFVA training, light-field depth, MAP/network super-resolution).
    # The image's torch is the CPU build: a GPU worker's image installs a CUDA build of torch 2.13.0 instead.
    command: ["worker", "tls://scheduler:8786", "--nthreads", "1", "--resources", "GPU=1", "--no-dashboard"]
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

  head:
    # The instance that owns the head (its devices passed through as in deploy/Containerfile's comment).
    <<: *image
    command: ["serve", "--config", "/etc/omm3d/head.toml", "--host", "0.0.0.0", "--data-dir", "/data/head"]
    depends_on: [db, scheduler]
    networks: [store, cluster, plant]
    ports: ["127.0.0.1:8000:8000"]  # behind the plant's TLS reverse proxy (docs/security.md)
    environment:
      <<: *dask-tls
      PGPASSFILE: /run/secrets/pgpass
    volumes:
      - head-data:/data/head
      - ./omm3d:/etc/omm3d:ro  # head.toml: [processing] address = "tls://scheduler:8786", [jobstore] url, head
      - ./secrets/tls:/run/secrets/tls:ro
    secrets: [pgpass]

  farm:
    # A processing-only instance ([jobstore] hardware = false): takes process/reprocess jobs. Until raw data is on
    # shared storage ([storage] url, docs/scale-out.md), it can reprocess only what its own data directory holds.
    <<: *image
    command: ["serve", "--config", "/etc/omm3d/farm.toml", "--host", "0.0.0.0", "--data-dir", "/data/farm"]
    depends_on: [db, scheduler]
    networks: [store, cluster, plant]
    environment:
      <<: *dask-tls
      PGPASSFILE: /run/secrets/pgpass
    volumes:
      - farm-data:/data/farm
      - ./omm3d:/etc/omm3d:ro
      - ./secrets/tls:/run/secrets/tls:ro
    secrets: [pgpass]

networks:
  store: {internal: true}    # PostgreSQL: the instances only
  cluster: {internal: true}  # Dask: scheduler, workers, instances only
  plant: {}                  # the HTTP API towards MES / dashboards

volumes:
  db-data: {}
  head-data: {}
  farm-data: {}

secrets:
  pgpassword: {file: ./secrets/pgpassword}
  pgpass: {file: ./secrets/pgpass}
