# omm3d beyond one PC (docs/scale-out.md): a head's service instance, a processing-only instance, PostgreSQL as the
# shared job store, a Dask cluster (scheduler, CPU workers, a GPU worker) that takes the processing steps, and an
# S3-compatible object store (MinIO) that holds raw data, uploads and results for all of them ([storage] url).
# Written for `docker compose` / `podman compose`; NOT run here (no container engine on the development machines):
# treat it as the reference layout, check it on your engine before production.
#
# Secrets (create the files, mode 0600, outside version control):
#   secrets/pgpassword             the database password (libpq reads it through PGPASSFILE, never from the TOML)
#   secrets/pgpass                 "db:5432:omm3d:omm3d:<password>" for the instances
#   secrets/tls/ca.pem             your CA; dask-*.pem/key: certificates it signed for scheduler, workers, clients
#                                  (mounted read-only at /run/secrets/tls)
#   secrets/minio-root-user, minio-root-password   MinIO's administrator (for creating the bucket and users only)
#   secrets/s3-instances           an AWS credentials file ("[default]", aws_access_key_id, aws_secret_access_key)
#                                  of a MinIO user that may read, write and delete in bucket omm3d only
#   secrets/s3-workers             the same for a user that may only read (s3:GetObject) in bucket omm3d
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
  networks: [cluster, objects]
  environment:
    <<: *dask-tls
    # A worker that dies running a task is replaced; the task is rerun at most this often, then the job fails.
    DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "2"
    # deploy/dask/omm3d.yaml: without Dask's MALLOC_TRIM_THRESHOLD_, which made the processing ~5x slower.
    DASK_CONFIG: /etc/dask
    # The workers read raw stacks and uploads from the object store by URL (the task names the [storage] section,
    # never a credential): botocore reads the workers' own read-only credentials from this file.
    AWS_SHARED_CREDENTIALS_FILE: /run/secrets/s3-workers
  secrets: [s3-workers]
  volumes:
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

  objects:
    # S3-compatible store of record ([storage] url = "s3://omm3d/plant", endpoint_url = "http://objects:9000"):
    # create bucket omm3d and the two users of secrets/s3-* once (mc admin), with a lifecycle rule expiring
    # plant/partial/ and incomplete multipart uploads after a day. Behind TLS (https) when it leaves one host.
    image: minio/minio
    command: ["server", "/data"]
    networks: [objects]
    environment:
      MINIO_ROOT_USER_FILE: /run/secrets/minio-root-user
      MINIO_ROOT_PASSWORD_FILE: /run/secrets/minio-root-password
    secrets: [minio-root-user, minio-root-password]
    volumes: [object-data:/data]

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
    # --preload: the processing (torch with it) is imported as the worker starts, so one that joins or that its
    # nanny restarts after a crash is ready when it registers (docs/scale-out.md).
    command: ["worker", "tls://scheduler:8786", "--nthreads", "1", "--no-dashboard",
              "--preload", "service.kinds.offline"]
    deploy: {replicas: 2}

  worker-gpu:
    <<: *dask-worker
    # Takes the steps tagged resources={"GPU": 1} (AFVA training, light-field depth, MAP/network super-resolution).
    # The image's torch is the CPU build: a GPU worker's image installs a CUDA build of torch 2.13.0 instead.
    command: ["worker", "tls://scheduler:8786", "--nthreads", "1", "--resources", "GPU=1", "--no-dashboard",
              "--preload", "service.kinds.offline"]
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

  head:
    # The instance that owns the head (its devices passed through as in deploy/Containerfile's comment).
    <<: *image
    command: ["serve", "--config", "/etc/omm3d/head.toml", "--host", "0.0.0.0", "--data-dir", "/data/head"]
    depends_on: [db, scheduler, objects]
    networks: [store, cluster, objects, plant]
    ports: ["127.0.0.1:8000:8000"]  # behind the plant's TLS reverse proxy (docs/security.md)
    environment:
      <<: *dask-tls
      PGPASSFILE: /run/secrets/pgpass
      AWS_SHARED_CREDENTIALS_FILE: /run/secrets/s3-instances
    volumes:
      - head-data:/data/head
      # head.toml: [processing] address = "tls://scheduler:8786", [jobstore] url, head, [storage] url, endpoint_url
      - ./omm3d:/etc/omm3d:ro
      - ./secrets/tls:/run/secrets/tls:ro
    secrets: [pgpass, s3-instances]

  farm:
    # A processing-only instance ([jobstore] hardware = false): takes process/reprocess jobs of every head, whose raw
    # data it reads from the object store ([storage] url, the same as the head's). farm.toml's [processing]
    # concurrency = 3, about the cluster's worker count, so one instance keeps every worker busy.
    <<: *image
    command: ["serve", "--config", "/etc/omm3d/farm.toml", "--host", "0.0.0.0", "--data-dir", "/data/farm"]
    depends_on: [db, scheduler, objects]
    networks: [store, cluster, objects, plant]
    environment:
      <<: *dask-tls
      PGPASSFILE: /run/secrets/pgpass
      AWS_SHARED_CREDENTIALS_FILE: /run/secrets/s3-instances
    volumes:
      - farm-data:/data/farm
      - ./omm3d:/etc/omm3d:ro
      - ./secrets/tls:/run/secrets/tls:ro
    secrets: [pgpass, s3-instances]

networks:
  store: {internal: true}    # PostgreSQL: the instances only
  cluster: {internal: true}  # Dask: scheduler, workers, instances only
  objects: {internal: true}  # the object store: instances and workers only
  plant: {}                  # the HTTP API towards MES / dashboards

volumes:
  db-data: {}
  head-data: {}
  farm-data: {}
  object-data: {}

secrets:
  pgpassword: {file: ./secrets/pgpassword}
  pgpass: {file: ./secrets/pgpass}
  minio-root-user: {file: ./secrets/minio-root-user}
  minio-root-password: {file: ./secrets/minio-root-password}
  s3-instances: {file: ./secrets/s3-instances}
  s3-workers: {file: ./secrets/s3-workers}
