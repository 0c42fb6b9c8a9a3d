"""Raw data, uploads and results on S3-compatible storage (``[storage] url = "s3://..."``, issue 15), against a real
S3 server on loopback (moto's, tests/s3_support.py) read behind the service's back with boto3.

Through ``omm3d serve``: a Z-sweep's raw frames and results are in the bucket with the SHA-256 the results index
and the job's manifest record; a download is served from the bucket once the local copy is gone, checked; an object
corrupted in the bucket is refused with a 502 naming it; a reprocess and a process job read their stack from the
bucket with the local copy gone, and give the results of the local copy bit for bit; deleting a job or an upload
removes its objects, and so does retention. What a Dask worker on another machine runs reads a stack by URL with
the credentials of its own environment only. Through :class:`service.storage.ObjectStore`: an upload killed
half-way (SIGKILL of the process uploading, mid multipart upload) leaves nothing under its final key; a ``file://``
store keeps the same protocol. An unreachable store fails the job naming its endpoint, the raw data kept in the
data directory; a bad ``[storage]`` section is refused naming the field, and the one shown over the API holds no
credential.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import tifffile
from pydantic import ValidationError

from drivers.config import ConfigError, InstrumentConfig, RetentionConfig, StorageConfig, load_config
from service import storage
from tests.s3_support import CREDENTIALS, s3, storage_head  # noqa: F401  (s3: the fixture)
from tests.test_api_support import REPO, ServerProcess, free_port, wait_for, write_config

SWEEP = {"kind": "zsweep", "z_um": {"start": -10, "stop": 40, "step": 5}, "outputs": ["sff"]}


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def bucket(s3):  # noqa: F811
    return s3.bucket()


@pytest.fixture(scope="module")
def head(tmp_path_factory, s3, bucket):  # noqa: F811
    with storage_head(tmp_path_factory.mktemp("head"), f"s3://{bucket}/plant/cell-1", s3.endpoint_url) as head:
        yield head


@pytest.fixture(scope="module")
def sweep(head):
    _, client = head
    job = client.wait(client.submit(SWEEP).id)
    assert job.state == "succeeded", job.error
    return job


def _job_objects(s3, bucket, job_id, root: str = "plant/cell-1") -> dict[str, bytes]:  # noqa: F811
    prefix = f"{root}/jobs/{job_id}/"
    return {key[len(prefix):]: data for key, data in s3.objects(bucket, prefix).items()}


def test_a_sweep_is_in_the_bucket_with_its_recorded_checksums(head, sweep, s3, bucket):  # noqa: F811
    server, client = head
    objects = _job_objects(s3, bucket, sweep.id)
    manifest = json.loads(objects.pop("manifest.json"))["files"]
    # Every object of the job is in its manifest with its own bytes' SHA-256 and size, and nothing else is there
    # (no temporary key under the job's prefix).
    assert set(objects) == set(manifest)
    for name, data in objects.items():
        assert manifest[name] == {"size": len(data), "sha256": _sha256(data)}, name
    # What the data directory holds, the bucket holds: raw frames, the acquisition record, job.json, results.
    local = server.data_dir / "jobs" / sweep.id
    assert set(manifest) == {p.relative_to(local).as_posix() for p in local.rglob("*") if p.is_file()}
    frames = sorted(name for name in manifest if name.startswith("raw/frame_"))
    assert len(frames) == 11 and {"raw/slices.jsonl", "raw/acquisition.json", "job.json"} <= set(manifest)
    # The results index records the same SHA-256 as the bucket's bytes.
    results = client.results(sweep.id).items
    assert {r.name for r in results} >= {"depth.tiff", "report.json"}
    for result in results:
        assert result.sha256 == _sha256(objects[f"results/{result.name}"]), result.name


def test_the_configuration_shown_over_the_api_holds_no_credential(head, s3, bucket):  # noqa: F811
    server, _ = head
    with server.http() as http:
        answer = http.get("/api/v1/config")
    assert answer.json()["storage"] == {"url": f"s3://{bucket}/plant/cell-1", "endpoint_url": s3.endpoint_url,
                                        "region": None, "profile": None}
    assert not any(secret in answer.text for secret in CREDENTIALS.values() if secret.startswith("omm3d-test"))


def test_a_download_comes_from_the_bucket_once_the_local_copy_is_gone(head, sweep, tmp_path):
    server, client = head
    recorded = {r.name: r.sha256 for r in client.results(sweep.id).items}
    shutil.rmtree(server.data_dir / "jobs" / sweep.id / "results")
    with server.http() as http:
        answer = http.get(f"/api/v1/jobs/{sweep.id}/results/depth.tiff")
    assert answer.status_code == 200, answer.text
    assert _sha256(answer.content) == recorded["depth.tiff"]
    assert answer.headers["etag"] == f'"{recorded["depth.tiff"]}"'
    # The checked copy is the data directory's again.
    assert _sha256((server.data_dir / "jobs" / sweep.id / "results" / "depth.tiff").read_bytes()) == \
        recorded["depth.tiff"]


def test_a_job_is_evaluated_again_from_the_bucket_once_the_local_copy_is_gone(head, sweep):
    server, client = head
    steps = [{"id": "s", "kind": "areal", "parameters": ["Sa", "Sq"]}]
    here = client.evaluate_job(sweep.id, steps)
    shutil.rmtree(server.data_dir / "jobs" / sweep.id / "results", ignore_errors=True)
    again = client.evaluate_job(sweep.id, steps)  # depth.x3p and uncertainty.tiff fetched and checked first
    assert [(c.name, c.value) for c in again.characteristics] == [(c.name, c.value) for c in here.characteristics]
    assert again.height_map == here.height_map and again.id == here.id + 1


def test_a_job_cut_off_by_a_crash_is_published_when_its_instance_starts_again(tmp_path, s3, bucket):  # noqa: F811
    config = write_config(tmp_path / "head.toml")
    config.write_text(config.read_text() + f'[storage]\nurl = "s3://{bucket}/crash"\nendpoint_url = '
                                           f'"{s3.endpoint_url}"\n')
    first = ServerProcess(tmp_path / "data", config).start()
    try:
        with first.http() as http:
            job_id = http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": {"start": -12, "stop": 400,
                                                                                "step": 2}}).json()["id"]
            wait_for(lambda: http.get(f"/api/v1/jobs/{job_id}").json()["progress"]["done"] >= 6, 60,
                     "the sweep to acquire")
    finally:
        first.kill()
    assert not s3.objects(bucket, f"crash/jobs/{job_id}/")  # the crash left it unpublished
    second = ServerProcess(tmp_path / "data", config).start()
    try:
        manifest_key = f"crash/jobs/{job_id}/manifest.json"
        wait_for(lambda: manifest_key in s3.objects(bucket, f"crash/jobs/{job_id}/"), 60, "the job's manifest")
        objects = _job_objects(s3, bucket, job_id, "crash")
        files = json.loads(objects.pop("manifest.json"))["files"]
        local = tmp_path / "data" / "jobs" / job_id
        # The kill may leave an atomic write's temporary file (.tmp-...); it is never published.
        assert set(files) == set(objects) == {q.relative_to(local).as_posix() for q in local.rglob("*")
                                              if q.is_file() and not q.name.startswith(".tmp-")}
        assert sum(name.startswith("raw/frame_") for name in files) >= 6
        with second.http() as http:
            assert http.get(f"/api/v1/jobs/{job_id}").json()["state"] == "interrupted"
    finally:
        second.stop()


def test_an_object_corrupted_in_the_bucket_is_refused(head, sweep, s3, bucket):  # noqa: F811
    server, client = head
    key = f"plant/cell-1/jobs/{sweep.id}/results/confidence.tiff"
    s3_client = s3.client()
    good = s3_client.get_object(Bucket=bucket, Key=key)["Body"].read()
    bad = bytearray(good)
    bad[len(bad) // 2] ^= 0xFF  # one flipped byte, same size
    s3_client.put_object(Bucket=bucket, Key=key, Body=bytes(bad))
    local = server.data_dir / "jobs" / sweep.id / "results" / "confidence.tiff"
    local.unlink(missing_ok=True)  # removed with the results by the test before, or not
    recorded = {r.name: r.sha256 for r in client.results(sweep.id).items}["confidence.tiff"]
    try:
        with server.http() as http:
            answer = http.get(f"/api/v1/jobs/{sweep.id}/results/confidence.tiff")
        assert answer.status_code == 502
        assert answer.json()["errors"] == [{"field": "name", "message": (
            f"s3://{bucket}/{key} does not match its recorded SHA-256 (recorded {recorded}, stored object "
            f"{_sha256(bytes(bad))}): refused")}]
        assert not local.exists()  # nothing of it was kept either
    finally:
        s3_client.put_object(Bucket=bucket, Key=key, Body=good)


def test_a_reprocess_reads_its_stack_from_the_bucket(head, sweep):
    server, client = head
    here = server.data_dir / "jobs" / sweep.id
    with server.http() as http:
        expected = tifffile.imread(io.BytesIO(http.get(f"/api/v1/jobs/{sweep.id}/results/depth.tiff").content))
    shutil.rmtree(here)  # raw frames, job.json, results: only the bucket has them now
    job = client.wait(client.submit({"kind": "reprocess", "job": sweep.id, "outputs": ["sff"]}).id)
    assert job.state == "succeeded", job.error
    assert not (here / "raw").exists()  # read into a temporary directory, not back into the data directory
    depth = tifffile.imread(server.data_dir / "jobs" / job.id / "results" / "depth.tiff")
    # The same frames through the same processing as the sweep's own, streamed as it was acquired.
    np.testing.assert_array_equal(depth, expected)


_WORKER = """
import pickle, sys
from service.kinds.offline import process_stack
args, kwargs = pickle.load(sys.stdin.buffer)
try:
    out = process_stack(*args, progress=lambda *values: None, **kwargs)
except ValueError as exc:
    sys.exit(f"refused: {exc}")
pickle.dump(out.dense.depth_um, sys.stdout.buffer)
"""


def test_a_worker_elsewhere_reads_a_stack_by_url_with_its_own_credentials(head, sweep, s3, tmp_path):  # noqa: F811
    """What a Dask worker on another machine runs: process_stack with the stack's URL and the [storage] section
    (no secret in either), in a process with no data directory of the service and only its own environment."""
    server, client = head
    from api_schemas import ProcessingOptions
    from drivers.config import CalibrationConfig

    with server.http() as http:
        expected = tifffile.imread(io.BytesIO(http.get(f"/api/v1/jobs/{sweep.id}/results/depth.tiff").content))
    config = load_config(server.config).storage
    url = storage.ObjectStore(config).url(f"jobs/{sweep.id}/raw")
    task = pickle.dumps(((url, None, None, ["sff"], ProcessingOptions(), CalibrationConfig()), {"stored": config}))
    assert b"omm3d-test" not in task  # the test credentials' key id and secret both start so
    home = tmp_path / "home"  # no ~/.aws of this machine's user
    home.mkdir()
    # Not on EC2 either: botocore would otherwise ask the instance metadata address for a role, 1 s per try.
    bare = {name: value for name, value in os.environ.items() if not name.startswith("AWS_")} | {
        "HOME": str(home), "AWS_EC2_METADATA_DISABLED": "true"}

    def work(env: dict[str, str]) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", _WORKER], input=task, capture_output=True, cwd=tmp_path,
                              env={**env, "PYTHONPATH": str(REPO)}, timeout=120)

    refused = work(bare)
    assert refused.returncode == 1
    assert refused.stderr.decode().strip().splitlines()[-1] == (
        f"refused: reading {url.removesuffix('/raw')}/manifest.json: the object store at {s3.endpoint_url} ({config.url}) failed: "
        "NoCredentialsError: Unable to locate credentials")
    done = work(bare | CREDENTIALS)
    assert done.returncode == 0, done.stderr.decode()
    np.testing.assert_array_equal(pickle.loads(done.stdout), expected)


def _camera_stack(heights: int = 6) -> np.ndarray:
    """A focus stack of scikit-image's camera photograph, blurred more the farther a slice is from the middle."""
    from scipy.ndimage import gaussian_filter
    from skimage import data

    image = data.camera()[160:288, 192:320].astype(np.float32) / 255
    return np.stack([gaussian_filter(image, 0.4 + abs(k - heights / 2)) for k in range(heights)]).astype(np.float32)


def test_an_upload_is_processed_from_the_bucket_and_deleted_with_its_objects(head, s3, bucket,  # noqa: F811
                                                                           tmp_path):
    server, client = head
    path = tmp_path / "stack.npy"
    np.save(path, _camera_stack())
    upload = client.upload(path)
    prefix = f"plant/cell-1/uploads/{upload.id}/"
    objects = s3.objects(bucket, prefix)
    assert _sha256(objects[f"{prefix}stack.npy"]) == upload.sha256 == _sha256(path.read_bytes())
    assert json.loads(objects[f"{prefix}manifest.json"])["files"] == {
        "stack.npy": {"size": upload.size_bytes, "sha256": upload.sha256}}
    spec = {"kind": "process", "upload": upload.id, "z_um": [0, 2, 4, 6, 8, 10], "outputs": ["sff"]}
    here = client.wait(client.submit(spec).id)  # from the data directory's copy
    shutil.rmtree(server.data_dir / "uploads" / upload.id)
    there = client.wait(client.submit(spec).id)  # from the bucket's
    assert here.state == there.state == "succeeded", (here.error, there.error)
    np.testing.assert_array_equal(*(tifffile.imread(server.data_dir / "jobs" / job.id / "results" / "depth.tiff")
                                    for job in (here, there)))
    with server.http() as http:
        for job in (here, there):
            assert http.delete(f"/api/v1/jobs/{job.id}").status_code == 204
        assert http.delete(f"/api/v1/uploads/{upload.id}").status_code == 204
    assert s3.objects(bucket, prefix) == {}
    for job in (here, there):
        assert s3.objects(bucket, f"plant/cell-1/jobs/{job.id}/") == {}


def test_an_interrupted_upload_never_appears_under_its_final_key(tmp_path, s3):  # noqa: F811
    bucket = s3.bucket()
    source = tmp_path / "frame.bin"
    source.write_bytes(np.random.default_rng(15).bytes(4 * storage.PART_BYTES))  # a multipart upload of 4 parts
    code = ("import sys; from pathlib import Path; from drivers.config import StorageConfig; "
            "from service.storage import ObjectStore; "
            "ObjectStore(StorageConfig(url=sys.argv[1], endpoint_url=sys.argv[2]))"
            ".put('jobs/j_half/raw/frame_0000.tiff', Path(sys.argv[3]))")
    child = subprocess.Popen([sys.executable, "-c", code, f"s3://{bucket}/t", s3.endpoint_url, str(source)],
                             cwd=REPO)
    s3_client = s3.client()
    try:
        # Killed as a power cut would, once its multipart upload has begun and before it completes.
        started = wait_for(lambda: s3_client.list_multipart_uploads(Bucket=bucket).get("Uploads"), 60,
                           "the multipart upload to begin", interval_s=0.01)
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL  # it did not finish first
    assert [u["Key"].split("/")[1] for u in started] == ["partial"]
    assert s3.objects(bucket) == {}  # not under the final key, nor a half object anywhere
    store = storage.ObjectStore(StorageConfig(url=f"s3://{bucket}/t", endpoint_url=s3.endpoint_url))
    assert not store.exists("jobs/j_half/raw/frame_0000.tiff") and store.list("jobs") == {}


def test_the_same_protocol_on_a_file_store(tmp_path):
    root = tmp_path / "data"
    (root / "jobs" / "j_1" / "raw").mkdir(parents=True)
    (root / "jobs" / "j_1" / "raw" / "frame_0000.tiff").write_bytes(b"frame")
    (root / "jobs" / "j_1" / "raw" / ".tmp-1234-frame_0001.tiff").write_bytes(b"half")  # an atomic write under way
    (root / "jobs" / "j_1" / "job.json").write_bytes(b"{}")
    store = storage.ObjectStore(StorageConfig(url=f"file://{tmp_path}/store"))
    manifest = store.publish(root, "jobs/j_1")
    assert manifest == {"job.json": {"size": 2, "sha256": _sha256(b"{}")},
                        "raw/frame_0000.tiff": {"size": 5, "sha256": _sha256(b"frame")}}
    assert sorted(store.list("jobs/j_1")) == ["jobs/j_1/job.json", "jobs/j_1/manifest.json",
                                              "jobs/j_1/raw/frame_0000.tiff"]
    assert list((tmp_path / "store" / storage.PARTIAL).iterdir()) == []  # every temporary file was moved
    (tmp_path / "store" / "jobs" / "j_1" / "raw" / "frame_0000.tiff").write_bytes(b"frbme")
    with pytest.raises(storage.ChecksumMismatch, match=f"^file://{tmp_path}/store/jobs/j_1/raw/frame_0000.tiff "
                                                        "does not match its recorded SHA-256"):
        store.restore("jobs/j_1", tmp_path / "back", "raw/")
    assert not (tmp_path / "back" / "raw" / "frame_0000.tiff").exists()
    with pytest.raises(storage.NotStored, match=f"^file://{tmp_path}/store/jobs/j_2 is not \\(completely\\) in "
                                                f"the object store file://{tmp_path}/store: it has no manifest.json$"):
        store.restore("jobs/j_2", tmp_path / "back")


def test_an_unreachable_store_fails_the_job_naming_it_and_keeps_the_raw_data(tmp_path, s3):  # noqa: F811
    endpoint = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    with storage_head(tmp_path, "s3://omm3d-away/cell-1", endpoint) as (_, client):
        job = client.wait(client.submit(SWEEP).id)
        assert job.state == "failed"
        assert job.error.startswith("uploading s3://omm3d-away/cell-1/jobs/"), job.error
        assert f"the object store at {endpoint} (s3://omm3d-away/cell-1) failed: EndpointConnectionError" in job.error
        assert job.error.endswith("; raw data and results are kept in the data directory")
        assert client.results(job.id).items == []  # nothing listed that other instances could not read
    raw = tmp_path / "data" / "jobs" / job.id / "raw"
    assert len(list(raw.glob("frame_*.tiff"))) == 11 and (raw / "slices.jsonl").exists()


@pytest.mark.parametrize(("section", "message"), [
    ({"url": "ftp://host/x"}, "storage.url: 'ftp://host/x' is neither s3://BUCKET/PREFIX nor file:///DIRECTORY"),
    ({"url": "s3://AKIA:secret@bucket/x"}, "storage.url: no credentials in the URL (the configuration is readable "
                                           "over the API); use AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY or a "
                                           "credentials file"),
    ({"url": "s3://Bucket_1/x"}, "storage.url: 'Bucket_1' is not a bucket name (3-63 lower-case letters, digits, "
                                 "dots, hyphens)"),
    ({"url": "s3://bucket/a/../b"}, "storage.url: the prefix 'a/../b' has an empty, '.' or '..' part"),
    ({"url": "file://relative/dir"}, "storage.url: 'file://relative/dir' is not file:///ABSOLUTE/DIRECTORY"),
    ({"url": "file:///srv/store", "region": "eu-west-1"}, "storage.url: endpoint_url, region and profile are for "
                                                          "an s3:// url only"),
    ({"region": "eu-west-1"}, "storage.url: endpoint_url, region and profile need an s3:// url"),
    ({"url": "s3://bucket/x", "endpoint_url": "http://user:pw@minio:9000"},
     "storage.endpoint_url: 'http://user:pw@minio:9000' is not http(s)://HOST[:PORT] (no path, no credentials)"),
])
def test_a_bad_storage_section_is_refused_naming_the_field(section, message):
    with pytest.raises(ValidationError) as info:
        InstrumentConfig.model_validate({"storage": section})
    assert [e["msg"] for e in info.value.errors()] == [f"Value error, {message}"]


def test_a_storage_section_in_a_file(tmp_path):
    path = tmp_path / "head.toml"
    path.write_text('[storage]\nurl = "s3://bucket/plant"\nendpoint_url = "https://minio.plant:9000"\n'
                    'region = "eu-central-1"\n')
    assert load_config(path).storage == StorageConfig(url="s3://bucket/plant", endpoint_url="https://minio.plant:9000",
                                                      region="eu-central-1")
    path.write_text('[storage]\nurl = "s3://bucket/plant"\nsecret = "x"\n')
    with pytest.raises(ConfigError, match=r"head.toml: storage.secret: Extra inputs are not permitted$"):
        load_config(path)


def test_the_storage_section_of_the_scale_out_document_is_a_valid_configuration(tmp_path):
    text = (REPO / "docs" / "scale-out.md").read_text(encoding="utf-8")
    section = text[text.index("## Raw data and results on S3-compatible storage"):]
    block = section[section.index("```toml\n") + 8:section.index("```", section.index("```toml\n") + 8)]
    (tmp_path / "head.toml").write_text(block, encoding="utf-8")
    assert load_config(tmp_path / "head.toml").storage == StorageConfig(
        url="s3://omm3d/plant", endpoint_url="https://objects.plant.example:9000", region="eu-central-1",
        profile="omm3d")


def test_retention_deletes_the_objects_too(tmp_path):
    from service import retention
    from service.files import DataDir
    from service.store import Store, UploadRecord

    data = DataDir(tmp_path / "data", StorageConfig(url=f"file://{tmp_path}/store"))
    records = Store(data.root)
    job, _ = records.create_job("zsweep", {"kind": "zsweep"}, actor="k1")
    for folder in (data.raw(job.id), data.results(job.id)):
        folder.mkdir(parents=True)
        (folder / "data.bin").write_bytes(folder.name.encode())
    records.finish(job.id, "succeeded")
    assert storage.publish_job(data, job.id) is None
    data.upload("u_000000000001").mkdir(parents=True)
    data.upload_stack("u_000000000001", "npy").write_bytes(b"stack")
    records.add_upload(UploadRecord(id="u_000000000001", filename="s.npy", format="npy", size_bytes=5,
                                    sha256=_sha256(b"stack"), shape=[3, 4, 5], dtype="uint8", created_at=0.0))
    storage.ObjectStore(data.storage).publish(data.root, "uploads/u_000000000001")
    store = storage.ObjectStore(data.storage)
    later = records.job(job.id).finished_at + 2 * retention.DAY_S
    # keep_raw_days: the raw objects go, the manifest first written anew without them; the results stay.
    report = retention.apply(records, data, RetentionConfig(keep_raw_days=1), now=later)
    assert report.raw == [job.id]
    assert sorted(store.list(f"jobs/{job.id}")) == [f"jobs/{job.id}/manifest.json", f"jobs/{job.id}/results/data.bin"]
    assert store.manifest(f"jobs/{job.id}") == {"results/data.bin": {"size": 7, "sha256": _sha256(b"results")}}
    # keep_days: the job's and the upload's objects go with their records.
    report = retention.apply(records, data, RetentionConfig(keep_days=1), now=later)
    assert (report.jobs, report.uploads) == ([job.id], ["u_000000000001"])
    assert store.list("jobs") == {} and store.list("uploads") == {}
    records.close()
