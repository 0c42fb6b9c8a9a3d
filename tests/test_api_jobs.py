"""The service through HTTP on a real uvicorn server on loopback, with the simulated instrument.

One server (a small simulated head looking at a 30 µm step) serves the whole module; each test submits its own
jobs. Depth results are checked against the simulator's ground truth, built here from the same configuration.
"""

from __future__ import annotations

import json
import threading

import cv2
import numpy as np
import plyfile
import pytest
import tifffile

from drivers.config import load_config
from drivers.sim import MicroscopeOptics, render_focus_stack, surfaces, world_from_config
from service.client import ApiError, Client
from tests.test_api_support import ServerProcess, wait_for, write_config

STEP_UM = 30.0
Z_STEP_UM = 2.0
SWEEP = {"start": -6.0, "stop": 36.0, "step": Z_STEP_UM}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", STEP_UM),
                        max_upload_bytes=4 << 20).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client(server):
    with Client(server.url, server.key) as c:
        yield c


@pytest.fixture(scope="module")
def truth_um(server):
    config = load_config(server.config)
    return world_from_config(config.optics, config.simulator).height_um


@pytest.fixture(scope="module")
def sweep(client):
    """One finished Z-sweep with dense and edge results and a step height, followed through its SSE events."""
    events = []
    spec = {"kind": "zsweep", "z_um": SWEEP, "exposure_us": 1500, "light": {"A": 60}, "outputs": ["sff", "eff"],
            "processing": {"step_height": {"reference": {"x": 5, "y": 10, "width": 60, "height": 100},
                                           "measure": {"x": 95, "y": 10, "width": 60, "height": 100}}}}
    job = client.submit(spec)
    done = client.wait(job.id, on_event=events.append)
    return done, events


def _error(response) -> str:
    return response.json()["detail"]


# -- access ------------------------------------------------------------------------------------------------------
def test_health_needs_no_key_and_everything_else_does(server):
    with server.http(key="") as http:
        http.headers.pop("X-API-Key")
        assert http.get("/api/v1/health").json()["status"] == "ok"
        for method, path in [("GET", "/api/v1/jobs"), ("POST", "/api/v1/jobs"), ("GET", "/api/v1/instrument"),
                             ("POST", "/api/v1/instrument/stop"), ("GET", "/api/v1/keys")]:
            answer = http.request(method, path)
            assert answer.status_code == 401, path
            assert "API key is required" in _error(answer)
        assert http.get("/api/v1/jobs", headers={"Authorization": "Bearer omm3d_00000000_nope"}).status_code == 401


def test_roles_decide_what_a_key_may_do(server, client):
    viewer = client.create_key("viewer", "dashboard")
    operator = client.create_key("operator", "PLC")
    with server.http(viewer.key) as http:
        assert http.get("/api/v1/jobs").status_code == 200
        refused = http.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": [0, 1, 2]})
        assert refused.status_code == 403
        assert _error(refused) == f"this needs the operator role; key {viewer.id} is viewer"
        assert http.post("/api/v1/instrument/stop").status_code == 403
    with Client(server.url, viewer.key) as as_viewer:
        assert as_viewer.me().model_dump(exclude={"created_at"}) == {"id": viewer.id, "role": "viewer",
                                                                     "label": "dashboard", "revoked_at": None,
                                                                     "expires_at": None}
    with server.http(operator.key) as http:
        assert http.get("/api/v1/keys").status_code == 403
        assert http.get("/api/v1/config").status_code == 403
    client.revoke_key(viewer.id)
    with server.http(viewer.key) as http:
        answer = http.get("/api/v1/jobs")
        assert answer.status_code == 401 and _error(answer) == f"API key {viewer.id} was revoked"
    listed = {k.id: k for k in client.keys()}
    assert listed[viewer.id].revoked_at is not None and listed[operator.id].role == "operator"


# -- validation --------------------------------------------------------------------------------------------------
BAD_REQUESTS = [
    ({"kind": "hologram", "z_um": [0, 1, 2]},
     "kind: unknown job kind 'hologram'; known kinds: 'zsweep', 'process', 'reprocess', 'calibrate_mla', "
     "'snapshot', 'burst', 'program'"),
    ({"z_um": [0, 1, 2]},
     "kind: missing; one of 'zsweep', 'process', 'reprocess', 'calibrate_mla', 'snapshot', 'burst', 'program' is "
     "required"),
    ({"kind": "zsweep", "z_um": {"start": 0, "stop": 200, "step": 0}}, "z_um.step: Input should be greater than 0"),
    ({"kind": "zsweep", "z_um": {"start": 10, "stop": 10, "step": 1}},
     "z_um: the range gives 1 slice(s); at least 3 are needed"),
    ({"kind": "zsweep", "z_um": []}, "z_um: 0 slice(s) given; at least 3 are needed"),
    ({"kind": "zsweep", "z_um": [0, 5, 5, 10]},
     "z_um: stage heights must be strictly increasing or strictly decreasing (no repeats)"),
    ({"kind": "zsweep", "z_um": {"start": 0, "stop": 20000, "step": 1}},
     "z_um: the range gives 20001 slices; at most 1000 are allowed"),
    ({"kind": "zsweep", "z_um": [0, 100, 13000]},
     "z_um: 1 height(s) outside the stage's travel -12500..12500 µm, e.g. 13000 µm"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "exposure_us": -5}, "exposure_us: Input should be greater than 0"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "light": {"A": 140}}, "light.A: Input should be less than or equal to 100"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "light": {"Q": 10}},
     "light: unknown channel(s) ['Q']; this light has ['A', 'B', 'C']"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "outputs": ["sff", "sff"]}, "outputs: each output may be named once"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "processing": {"window_px": 4}},
     "processing.window_px: must be odd, got 4"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "processing": {"eff_lower": 0.9, "eff_upper": 0.5}},
     "processing: eff_lower (0.9) must be below eff_upper (0.5)"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "processing": {"step_height": {
        "reference": {"x": 0, "y": 0, "width": 10, "height": 10},
        "measure": {"x": 150, "y": 0, "width": 20, "height": 10}}}},
     "processing.step_height.measure: region {'x': 150, 'y': 0, 'width': 20, 'height': 10} extends beyond the "
     "160x120 image"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "processing": {"aggregation": "mean"}},
     "processing.aggregation: Input should be 'box' or 'afva'"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "processing": {"afva_epochs": -1}},
     "processing.afva_epochs: Input should be greater than or equal to 0"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "processing": {"max_uncertainty_um": 0}},
     "processing.max_uncertainty_um: Input should be greater than 0"),
    ({"kind": "snapshot", "processing": {"max_uncertainty_um": 1.0}},
     "processing: max_uncertainty_um applies to Z-sweeps, not to light-field depth"),
    ({"kind": "zsweep", "z_um": [0, 1, 2], "exposure": 5}, "exposure: Extra inputs are not permitted"),
    ({"kind": "process", "upload": "u_000000000000", "z_um": [0, 1, 2]}, "upload: no upload 'u_000000000000'"),
    ({"kind": "reprocess", "job": "j_000000000000"}, "job: no Z-sweep job 'j_000000000000'"),
]


@pytest.mark.parametrize("body, detail", BAD_REQUESTS, ids=[d.split(":")[0] + str(i) for i, (_, d)
                                                             in enumerate(BAD_REQUESTS)])
def test_bad_requests_answer_422_naming_the_field(server, body, detail):
    with server.http() as http:
        answer = http.post("/api/v1/jobs", json=body)
    assert answer.status_code == 422
    assert _error(answer) == detail
    assert answer.json()["errors"][0]["field"] == detail.split(":")[0]


def test_a_body_that_is_not_json_is_refused(server):
    with server.http() as http:
        answer = http.post("/api/v1/jobs", content=b"{nope", headers={"Content-Type": "application/json"})
    assert answer.status_code == 422 and "JSON" in _error(answer)


# -- jobs --------------------------------------------------------------------------------------------------------
def test_zsweep_end_to_end_against_ground_truth(client, sweep, truth_um, tmp_path):
    job, events = sweep
    assert job.state == "succeeded", job.error
    assert job.progress.fraction == 1.0 and job.progress.done == job.progress.total == 22
    # SSE: the current state first, then per-slice progress in order, then the final state.
    assert events[0].type == "state"
    acquired = [e.progress.done for e in events if e.type == "progress" and e.progress.phase == "acquiring"]
    assert acquired[-22:] == list(range(1, 23))
    assert events[-1].type == "state" and events[-1].state == "succeeded"
    fractions = [e.progress.fraction for e in events]
    assert fractions == sorted(fractions)

    listed = {r.name: r for r in client.results(job.id).items}
    assert {"depth.tiff", "confidence.tiff", "depth.png", "all_in_focus.png", "points.ply", "edges.ply",
            "report.json"} <= set(listed)
    assert listed["depth.tiff"].media_type == "image/tiff" and len(listed["depth.tiff"].sha256) == 64

    depth = tifffile.imread(client.download(job.id, "depth.tiff", tmp_path / "depth.tiff"))
    assert depth.dtype == np.float32 and depth.shape == truth_um.shape
    valid = np.isfinite(depth)
    # Away from the step edge (where defocus of the upper level blurs over the lower one) nearly all points are
    # measured and accurate to a fraction of the Z step.
    interior = np.ones_like(valid)
    interior[:, 70:90] = False
    assert valid[interior].mean() > 0.95
    error_um = depth[valid & interior] - truth_um[valid & interior]
    assert np.sqrt(np.mean(error_um ** 2)) < 0.25 * Z_STEP_UM

    cloud = plyfile.PlyData.read(str(client.download(job.id, "points.ply", tmp_path / "points.ply")))
    vertices = cloud["vertex"]
    assert len(vertices) == int(valid.sum())
    px_um = client.instrument().px_um
    col = np.rint(np.asarray(vertices["x"]) / px_um).astype(int)
    row = truth_um.shape[0] - 1 - np.rint(np.asarray(vertices["y"]) / px_um).astype(int)  # y runs up the image
    assert np.sqrt(np.mean((np.asarray(vertices["z"]) - truth_um[row, col]) ** 2)) < 0.5 * Z_STEP_UM

    report = json.loads((client.download(job.id, "report.json", tmp_path / "report.json")).read_text())
    # The heights are the positions read back from the stage (servo jitter), not the targets.
    assert report["slices"] == 22 and report["z_range_um"] == pytest.approx([-6.0, 36.0], abs=0.1)
    assert abs(report["step_height"]["step_height_um"] - STEP_UM) < 0.02 * STEP_UM
    assert report["run"]["instrument"]["config"]["simulator"]["surface"] == "step"
    assert report["run"]["software"]["numpy"] == np.__version__
    assert report["sff"]["valid_fraction"] == pytest.approx(valid.mean(), abs=1e-6)
    # The per-point uncertainty: where depth is, and nowhere else, and it bounds the error. Measured here: 99.8 % of
    # the interior's valid points within 2 sigma (conservative on this simulator scene; the 90-98 % band of issue
    # 12 is measured on the held-out scenes of bench/bench_realtex.py, docs/processing.md). Below 90 % the model
    # would understate the error.
    assert listed["uncertainty.tiff"].media_type == "image/tiff"
    sigma = tifffile.imread(client.download(job.id, "uncertainty.tiff", tmp_path / "uncertainty.tiff"))
    assert sigma.dtype == np.float32 and np.array_equal(np.isfinite(sigma), valid) and (sigma[valid] > 0).all()
    within = np.abs(depth - truth_um)[valid & interior] <= 2 * sigma[valid & interior]
    assert within.mean() > 0.90, within.mean()
    assert report["sff"]["median_uncertainty_um"] == pytest.approx(float(np.median(sigma[valid])), rel=1e-6)
    # The default limit, 0.75 of the Z step measured from the stage's read-back positions (servo jitter).
    assert report["sff"]["options"]["max_uncertainty_um"] == pytest.approx(0.75 * Z_STEP_UM, rel=0.01)
    timings = report["timings_s"]
    assert 0 < timings["first_to_last_slice"] < timings["first_slice_to_results"]


def test_raw_data_is_kept_with_settings_and_positions(server, sweep):
    job, _ = sweep
    job_dir = server.data_dir / "jobs" / job.id
    acquisition = json.loads((job_dir / "raw" / "acquisition.json").read_text())
    assert acquisition["complete"] and len(acquisition["slices"]) == 22
    first = acquisition["slices"][0]
    assert first["z_target_um"] == -6.0 and abs(first["z_um"] + 6.0) < 0.1 and first["exposure_us"] == 1500
    frame = tifffile.imread(job_dir / "raw" / first["file"])
    assert frame.shape == (120, 160) and frame.dtype == np.uint8 and frame.mean() > 5
    info = json.loads((job_dir / "job.json").read_text())
    assert info["spec"]["light"] == {"A": 60.0} and info["instrument"]["config"]["stage"]["velocity_um_s"] == 5000


def test_downloads_cannot_escape_the_job_directory(server, sweep):
    job, _ = sweep
    with server.http() as http:
        for name in ["..%2Fjob.json", "%2E%2E", ".hidden"]:
            answer = http.get(f"/api/v1/jobs/{job.id}/results/{name}")
            assert answer.status_code in (404, 422), name
        answer = http.get(f"/api/v1/jobs/{job.id}/results/job.json")
        assert answer.status_code == 404 and _error(answer) == f"name: job {job.id} has no result 'job.json'"


def test_idempotency_key_returns_the_first_job(server):
    body = {"kind": "zsweep", "z_um": [0, 2, 4], "outputs": ["sff"]}
    with server.http() as http:
        first = http.post("/api/v1/jobs", json=body, headers={"Idempotency-Key": "cell3-part17"})
        again = http.post("/api/v1/jobs", json=body, headers={"Idempotency-Key": "cell3-part17"})
        other = http.post("/api/v1/jobs", json={**body, "z_um": [0, 2, 6]}, headers={"Idempotency-Key": "cell3-part17"})
        total = http.get("/api/v1/jobs", params={"limit": 200}).json()["items"]
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"] and again.headers["Idempotent-Replayed"] == "true"
    assert other.status_code == 409 and "cell3-part17" in _error(other)
    assert sum(1 for j in total if j["spec"]["z_um"] == [0.0, 2.0, 4.0]) == 1


def test_cancel_queued_and_running_jobs(client, server):
    long = client.submit({"kind": "zsweep", "z_um": {"start": 0, "stop": 300, "step": 1}})
    queued = client.submit({"kind": "zsweep", "z_um": [0, 1, 2]})
    wait_for(lambda: client.job(long.id).progress.done >= 2, 30, "the long sweep to acquire")
    cancelled = client.cancel(queued.id)
    assert cancelled.state == "cancelled" and cancelled.error == "cancelled before it started"
    client.cancel(long.id)
    stopped = wait_for(lambda: (j := client.job(long.id)).state != "running" and j, 30, "the cancel")
    assert stopped.state == "cancelled" and "raw data is kept" in stopped.error
    acquisition = json.loads((server.data_dir / "jobs" / long.id / "raw" / "acquisition.json").read_text())
    assert not acquisition["complete"] and len(acquisition["slices"]) >= 2
    with pytest.raises(ApiError) as info:
        client.cancel(long.id)
    assert info.value.status == 409 and info.value.detail == f"job_id: job {long.id} has already cancelled"


def test_processing_overlaps_the_next_acquisition(client):
    first = client.submit({"kind": "zsweep", "z_um": SWEEP, "outputs": ["sff", "eff"]})
    second = client.submit({"kind": "zsweep", "z_um": [0, 2, 4]})
    first, second = client.wait(first.id), client.wait(second.id)
    assert first.state == second.state == "succeeded"
    # The second sweep had the hardware while the first one's results were still being computed and written.
    assert second.started_at < first.finished_at


def test_listing_filters_by_state_and_pages(client):
    page = client.jobs(state=["cancelled"], limit=1)
    assert page.total >= 2 and len(page.items) == 1 and page.items[0].state == "cancelled"
    assert page.next is not None and "offset=1" in page.next
    second = client.jobs(state=["cancelled"], limit=1, offset=1)
    assert second.items[0].id != page.items[0].id
    with pytest.raises(ApiError) as info:
        client.jobs(state=["exploded"])
    assert info.value.status == 422 and info.value.detail.startswith("state.0: Input should be")


# -- uploads and offline processing ------------------------------------------------------------------------------
def _cap_stack():
    optics = MicroscopeOptics()
    cap = surfaces.spherical_cap((96, 128), optics.px_um, radius_um=120.0, height_um=20.0, texture_seed=5)
    return render_focus_stack(cap, np.arange(-4.0, 26.0, 2.0), optics=optics, seed=1)


def test_process_job_on_an_uploaded_tiff(client, tmp_path):
    stack = _cap_stack()
    path = tmp_path / "stack.tiff"
    tifffile.imwrite(path, stack.stack)
    upload = client.upload(path)
    assert upload.format == "tiff" and upload.shape == [15, 96, 128] and upload.dtype == "uint8"
    job = client.run({"kind": "process", "upload": upload.id, "z_um": stack.z_um.tolist(), "px_um": stack.px_um,
                      "outputs": ["sff"]}, tmp_path / "out")
    assert job.state == "succeeded"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(r.name for r in client.results(job.id).items)
    depth = tifffile.imread(tmp_path / "out" / "depth.tiff")
    valid = np.isfinite(depth)
    assert valid.mean() > 0.75  # 0.83 measured: the cap's steep rim is dropped as low-confidence
    assert np.sqrt(np.mean((depth[valid] - stack.height_um[valid]) ** 2)) < 0.25 * 2.0


def test_upload_validation(client, server, tmp_path):
    flat = tmp_path / "flat.npy"
    np.save(flat, np.zeros((8, 8), np.uint8))
    text = tmp_path / "notes.txt"
    text.write_text("not a stack")
    few = tmp_path / "few.npy"
    np.save(few, np.zeros((2, 8, 8), np.uint8))
    cases = {flat: "file: a stack must be 3-D (slices, rows, columns); this npy is [8, 8]",
             text: "file: not a TIFF, .npy or X3P file (unrecognised first bytes)",
             few: "file: 2 slices; between 3 and 1000 are needed"}
    for path, detail in cases.items():
        with pytest.raises(ApiError) as info:
            client.upload(path)
        assert info.value.status == 422 and info.value.detail == detail
    with server.http() as http:
        chunked = http.post("/api/v1/uploads", content=iter([b"--x\r\n"]),
                            headers={"Content-Type": "multipart/form-data; boundary=x"})
    assert chunked.status_code == 411 and _error(chunked) == "file: uploads must declare their Content-Length"
    big = tmp_path / "big.npy"
    np.save(big, np.zeros((5, 1024, 1024), np.uint8))
    with pytest.raises(ApiError) as info:
        client.upload(big)
    assert info.value.status == 413 and "exceeds the limit of 4194304 bytes" in info.value.detail
    ok = tmp_path / "ok.npy"
    np.save(ok, np.zeros((3, 8, 8), np.uint16))
    upload = client.upload(ok)
    with pytest.raises(ApiError) as info:
        client.submit({"kind": "process", "upload": upload.id, "z_um": [0, 1, 2, 3]})
    assert info.value.detail == "z_um: 4 heights given for an upload of 3 slices"
    # Refused uploads leave nothing behind.
    assert [p.name for p in (server.data_dir / "uploads").iterdir() if not any(p.glob("stack.*"))] == []


def _small_cap_upload(client, tmp_path) -> tuple[str, list[float]]:
    stack = _cap_stack()
    path = tmp_path / "small.npy"
    np.save(path, stack.stack[::2, 16:64, 24:72])
    return client.upload(path).id, stack.z_um[::2].tolist()


def test_afva_aggregation_reports_its_run_and_time_estimate(client, tmp_path):
    upload, z_um = _small_cap_upload(client, tmp_path)
    events = []
    job = client.submit({"kind": "process", "upload": upload, "z_um": z_um, "outputs": ["sff"],
                         "processing": {"aggregation": "afva", "afva_epochs": 3, "afva_seed": 7}})
    done = client.wait(job.id, on_event=events.append)
    assert done.state == "succeeded", done.error
    training = [e.progress for e in events if e.progress.phase == "processing" and e.progress.eta_s is not None]
    assert training, "no progress event carried a time estimate"
    assert all(0.9 <= p.fraction <= 1.0 for p in training)
    assert [p.fraction for p in training] == sorted(p.fraction for p in training)
    assert done.progress.fraction == 1.0
    client.download(job.id, "report.json", tmp_path / "report.json")
    report = json.loads((tmp_path / "report.json").read_text())
    run = report["sff"]["aggregation"]
    assert run["method"] == "afva" and run["device"] == "cpu" and run["tiles"] == 1
    assert run["epochs"] == 3 and run["seed"] == 7 and run["train_s"] > 0
    assert report["sff"]["options"]["aggregation"] == "afva"


def test_cancel_during_afva_training_writes_no_results(client, tmp_path):
    upload, z_um = _small_cap_upload(client, tmp_path)
    job = client.submit({"kind": "process", "upload": upload, "z_um": z_um,
                         "processing": {"aggregation": "afva", "afva_epochs": 1000}})
    training = wait_for(lambda: (j := client.job(job.id)).progress.eta_s is not None and j, 60, "AFVA to train")
    assert training.progress.eta_s > 0
    client.cancel(job.id)
    stopped = wait_for(lambda: (j := client.job(job.id)).state != "running" and j, 30, "the cancel")
    assert stopped.state == "cancelled"
    assert stopped.error == "cancelled while processing; raw data is kept"
    assert client.results(job.id).items == []


def test_processing_failure_fails_the_job_with_the_reason(server, client, tmp_path):
    stack = np.random.default_rng(0).random((4, 16, 16))
    path = tmp_path / "stack.npy"
    np.save(path, stack)
    upload = client.upload(path)
    # A NaN stack is refused at upload (tests/test_hardening.py): damage the stored file behind the service's back.
    stack[2, 5, 5] = np.nan
    np.save(server.data_dir / "uploads" / upload.id / "stack.npy", stack)
    job = client.wait(client.submit({"kind": "process", "upload": upload.id, "z_um": [0, 1, 2, 3]}).id)
    assert job.state == "failed"
    assert job.error.startswith("processing failed: ") and "NaN" in job.error
    assert client.results(job.id).items == []


def test_reprocess_a_finished_sweep_with_new_options(client, sweep, tmp_path):
    source, _ = sweep
    job = client.wait(client.submit({"kind": "reprocess", "job": source.id, "outputs": ["sff"],
                                     "processing": {"window_px": 7, "refine": False}}).id)
    assert job.state == "succeeded", job.error
    report = json.loads(client.download(job.id, "report.json", tmp_path / "r.json").read_text())
    assert report["sff"]["options"]["window"] == 7 and report["sff"]["options"]["refine"] is False
    assert report["run"]["px_um"] == pytest.approx(client.instrument().px_um)


def test_max_uncertainty_decides_validity(client, sweep, tmp_path):
    source, _ = sweep
    kept = {}
    for limit in (0.2, 2.0):
        job = client.wait(client.submit({"kind": "reprocess", "job": source.id, "outputs": ["sff", "eff"],
                                         "processing": {"max_uncertainty_um": limit}}).id)
        assert job.state == "succeeded", job.error
        sigma = tifffile.imread(client.download(job.id, "uncertainty.tiff", tmp_path / f"u{limit}.tiff"))
        report = json.loads(client.download(job.id, "report.json", tmp_path / f"r{limit}.json").read_text())
        assert report["sff"]["options"]["max_uncertainty_um"] == limit
        assert report["eff"]["options"]["max_uncertainty_um"] == limit
        assert np.nanmax(sigma) <= limit  # no valid point is less certain than the limit asks
        kept[limit] = (np.isfinite(sigma).mean(), report["eff"]["edge_points"])
    # A stricter limit keeps fewer points and fewer edge points.
    assert kept[0.2][0] < kept[2.0][0] and kept[0.2][1] < kept[2.0][1]


# -- instrument --------------------------------------------------------------------------------------------------
def test_direct_commands(client, server):
    status = client.home_stage()
    assert status.stage["referenced"]
    status = client.move_stage(120.0)
    assert abs(status.stage["position_um"] - 120.0) < 0.1 and status.stage["on_target"]
    status = client.set_light({"B": 30})
    assert status.light["B"] == {"on": True, "intensity_pct": 30.0} and not status.light["A"]["on"]
    image = cv2.imdecode(np.frombuffer(client.snapshot(), np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape == (120, 160) and image.dtype == np.uint8 and image.mean() > 5
    with pytest.raises(ApiError) as info:
        client.move_stage(20000.0)
    assert info.value.status == 422 and info.value.detail == \
        "z_um: 20000 µm is outside the stage's travel -12500..12500 µm"
    with server.http() as http:
        answer = http.post("/api/v1/instrument/light", json={"channels": {"A": 101}})
    assert answer.status_code == 422 and _error(answer) == "channels.A: Input should be less than or equal to 100"


def test_emergency_stop_during_a_job(client, server):
    job = client.submit({"kind": "zsweep", "z_um": {"start": 0, "stop": 400, "step": 1}, "light": {"A": 50}})
    wait_for(lambda: client.job(job.id).progress.done >= 3, 30, "the sweep to acquire")
    with pytest.raises(ApiError) as info:
        client.move_stage(10.0)
    assert info.value.status == 409 and info.value.detail == f"instrument: the hardware is in use by {job.id}"
    status = client.emergency_stop("door opened")
    assert status.emergency_stopped and status.emergency_reason == "door opened"
    failed = wait_for(lambda: (j := client.job(job.id)).state != "running" and j, 10, "the job to fail")
    assert failed.state == "failed"
    assert failed.error.startswith("emergency stop: door opened; ") and "kept as raw data" in failed.error
    status = client.instrument()
    assert not status.stage["moving"] and not any(ch["on"] for ch in status.light.values())
    acquisition = json.loads((server.data_dir / "jobs" / job.id / "raw" / "acquisition.json").read_text())
    assert len(acquisition["slices"]) >= 3 and acquisition["stopped_because"].startswith("instrument: door opened")
    # Latched: hardware jobs wait and direct commands are refused until reset.
    waiting = client.submit({"kind": "zsweep", "z_um": [0, 2, 4]})
    with pytest.raises(ApiError) as info:
        client.move_stage(10.0)
    assert info.value.status == 503 and "reset" in info.value.detail
    threading.Event().wait(0.8)
    assert client.job(waiting.id).state == "queued"
    client.reset()
    assert client.wait(waiting.id).state == "succeeded"


def test_openapi_documents_units_examples_and_errors(server):
    with server.http() as http:
        schema = http.get("/api/v1/openapi.json").json()
    models = schema["components"]["schemas"]
    assert {"ZSweepSpec", "ProcessSpec", "ReprocessSpec", "Job", "ErrorResponse", "ResultList"} <= set(models)
    assert "µs" in models["ZSweepSpec"]["properties"]["exposure_us"]["description"]
    assert "µm" in models["ZRange"]["properties"]["step"]["description"]
    submit = schema["paths"]["/api/v1/jobs"]["post"]
    assert {"202", "401", "403", "409", "422"} <= set(submit["responses"])
    assert submit["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith("ErrorResponse")
    assert "zsweep-range" in submit["requestBody"]["content"]["application/json"]["examples"]
    assert {"APIKeyHeader", "HTTPBearer"} <= set(schema["components"]["securitySchemes"])
