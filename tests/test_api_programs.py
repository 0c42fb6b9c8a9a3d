"""Measurement programs through HTTP and the CLI on a real uvicorn server with the simulated head.

The server starts on a data directory that already holds program files (as an integrator keeps them in git): a
step-height program in TOML and an invalid one that must be skipped with its field named. The head looks at the
simulator's 30 µm step; the characteristics are checked against the same evaluation of the simulator's exact height
map (its truth), the verdicts against tolerances that include or exclude it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest
import skimage.data
import tifffile

from drivers.config import load_config
from drivers.sim import MicroscopeOptics, render_focus_stack, surfaces, world_from_config
from processing.evaluation import evaluate
from processing.x3p import write_x3p
from service.client import ApiError, Client
from tests.test_api_support import REPO, ServerProcess, write_config

STEP_UM = 30.0
STEP_TOML = """
description = "Height of the 30 um step over its base"

[acquisition]
kind = "zsweep"
z_um = {start = -6, stop = 36, step = 2}
exposure_us = 1500
light = {A = 60}

[[evaluation]]
id = "step"
kind = "step_height"
reference = {shape = "rectangle", unit = "px", x = 5, y = 10, width = 60, height = 100}
measure = {shape = "rectangle", unit = "px", x = 95, y = 10, width = 60, height = 100}

[tolerances."step.height"]
nominal = 30.0
lower = 29.7
upper = 30.3
unit = "um"
"""
# No limit on the tolerance: the file is invalid and must be skipped with that field named.
BROKEN_TOML = STEP_TOML.replace("lower = 29.7\nupper = 30.3\n", "")


def _definition(**changes) -> dict:
    """The step-height program as JSON, with top-level fields replaced."""
    return {**tomllib.loads(STEP_TOML), **changes}


def _tolerance(lower: float, upper: float) -> dict:
    return {"step.height": {"nominal": STEP_UM, "lower": lower, "upper": upper, "unit": "um"}}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("programs")
    folder = root / "data" / "programs"
    folder.mkdir(parents=True)
    for name, text in (("step-height.toml", STEP_TOML), ("broken.toml", BROKEN_TOML)):
        (folder / name).write_text(text, encoding="utf-8")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", STEP_UM)).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client(server, request):
    api = Client(server.url, server.key)
    request.addfinalizer(api.close)
    return api


@pytest.fixture(scope="module")
def truth_um(server) -> float:
    """The step height the same evaluation step finds on the simulator's exact height map."""
    config = load_config(server.config)
    world = world_from_config(config.optics, config.simulator)
    step = _definition()["evaluation"]
    [truth] = evaluate(world.height_um, config.optics.px_um, step)
    return truth["value"]


@pytest.fixture(scope="module")
def variants(client):
    """Programs beside the file's: a tolerance that excludes the step, and a sweep that never reaches its top
    (the sweep stops at 10 um: the top level is never in focus, its points are invalid). PUT makes them once."""
    client.put_program("step-height-tight", _definition(tolerances=_tolerance(30.5, 31.0)))
    client.put_program("step-height-short", _definition(
        acquisition={"kind": "zsweep", "z_um": {"start": -6, "stop": 10, "step": 2}, "exposure_us": 1500,
                     "light": {"A": 60}}))


@pytest.fixture(scope="module")
def first_run(client):
    """Serial 4711 measured with version 1 of the program from the file."""
    job = client.run_program("step-height", "4711", part_id="bp-7702", context={"order": "A-1020"})
    return client.wait(job.id)


def test_a_program_file_in_the_data_dir_is_loaded_and_a_broken_one_skipped_naming_the_field(client, server):
    assert [p.name for p in client.programs().items] == ["step-height"]
    program = client.program("step-height")
    assert program.version == 1 and program.source == "file:programs/step-height.toml"
    assert "program file skipped: broken.toml: tolerances.step.height: needs a lower or an upper limit" in \
        server.log()


def test_step_height_program_is_within_1_percent_of_the_truth_and_ok(client, first_run, truth_um, tmp_path):
    assert truth_um == pytest.approx(STEP_UM, abs=1e-9)  # two flat levels: the fit is exact to float64
    assert first_run.state == "succeeded", first_run.error
    [height] = first_run.characteristics
    assert height.name == "step.height" and height.unit == "um"
    # The accuracy goal for step heights: 1 % (measured 0.15 % on this head).
    assert abs(height.value - truth_um) / truth_um < 0.01
    # The fit weighted by the per-point uncertainty of SFF (scaled by the Birge ratio): measured 0.22 um; below
    # half a Z step (1 um), and the error lies within twice it.
    assert 0 < height.uncertainty < 1.0 and abs(height.value - truth_um) < 2 * height.uncertainty
    assert (height.nominal, height.lower, height.upper, height.verdict) == (30.0, 29.7, 30.3, "ok")
    assert first_run.verdict == "ok"
    ref = first_run.program
    assert (ref.name, ref.version, ref.serial, ref.part_id, ref.context) == \
        ("step-height", 1, "4711", "bp-7702", {"order": "A-1020"})
    assert ref.sha256 == client.program("step-height", 1).sha256

    # characteristics.json carries the same, and the program version it came from.
    path = client.download(first_run.id, "characteristics.json", tmp_path / "characteristics.json")
    record = json.loads(path.read_text())
    assert record["verdict"] == "ok" and record["serial"] == "4711"
    assert record["program"] == {"name": "step-height", "version": 1, "sha256": ref.sha256}
    assert record["characteristics"] == [c.model_dump(mode="json") for c in first_run.characteristics]
    names = {r.name for r in client.results(first_run.id).items}
    assert {"characteristics.json", "depth.tiff", "report.json"} <= names


def test_a_tolerance_that_excludes_the_value_gives_nok(client, variants):
    job = client.wait(client.run_program("step-height-tight", "4712").id)
    [height] = job.characteristics
    assert height.value < 30.5 and height.verdict == "nok" and job.verdict == "nok"
    runs = client.jobs(program="step-height-tight")
    assert job.id in [j.id for j in runs.items] and {j.program.name for j in runs.items} == {"step-height-tight"}


def test_a_level_the_sweep_never_focuses_is_not_evaluable(client, variants):
    job = client.wait(client.run_program("step-height-short", "4713").id)
    [height] = job.characteristics
    assert job.state == "succeeded"
    assert height.value is None and height.verdict == "not_evaluable" and job.verdict == "not_evaluable"
    assert "points in the measure region are valid" in height.reason


def test_an_evaluation_that_fails_fails_the_job_and_keeps_the_measurement(client):
    # A unit the characteristic does not have: only the evaluation can tell (the step's units are its own).
    client.put_program("step-height-mm", _definition(tolerances={"step.height": {"nominal": 0.03, "lower": 0.0297,
                                                                                 "upper": 0.0303, "unit": "mm"}}))
    job = client.wait(client.run_program("step-height-mm", "4716").id)
    assert job.state == "failed" and job.verdict is None and job.characteristics == []
    assert job.error == ("evaluation failed: tolerances[step.height].unit: 'mm' does not match the characteristic's "
                         "unit 'um'")
    names = {r.name for r in client.results(job.id).items}
    assert "depth.tiff" in names and "characteristics.json" not in names


def _upload_step(client, tmp_path, **texture) -> tuple[str, np.ndarray, float]:
    optics = MicroscopeOptics()
    surface = surfaces.step((96, 128), optics.px_um, height_um=20.0, **texture)
    z_um = np.arange(-6.0, 27.0, 1.5)
    stack = render_focus_stack(surface, z_um, optics=optics, seed=11)
    path = tmp_path / "stack.tiff"
    tifffile.imwrite(path, stack.stack)
    return client.upload(path).id, z_um, optics.px_um


def _upload_program(client, name: str) -> None:
    regions = {"reference": {"shape": "rectangle", "unit": "px", "x": 4, "y": 4, "width": 48, "height": 88},
               "measure": {"shape": "rectangle", "unit": "px", "x": 76, "y": 4, "width": 48, "height": 88}}
    client.put_program(name, _definition(evaluation=[{"id": "step", "kind": "step_height", **regions}],
                                         tolerances={"step.height": {"nominal": 20.0, "lower": 19.8, "upper": 20.2,
                                                                     "unit": "um"}}))


def test_a_run_on_an_uploaded_stack_of_a_real_photograph(client, tmp_path):
    # A texture the pipeline was not tuned on: scikit-image's gravel photograph (91-95 % of points valid; its brick
    # photograph gives 29 %, below min_valid_fraction: not evaluable, as it should be).
    upload, z_um, px_um = _upload_step(client, tmp_path, texture="image", texture_image=skimage.data.gravel())
    _upload_program(client, "upload-step")
    job = client.wait(client.run_program("upload-step", "u-1", upload=upload, z_um=z_um.tolist(),
                                         px_um=px_um).id)
    assert job.state == "succeeded", job.error
    [height] = job.characteristics
    assert abs(height.value - 20.0) / 20.0 < 0.01 and job.verdict == "ok"  # the 1 % goal
    assert job.spec.upload == upload


def test_a_textureless_measure_region_has_no_valid_points_and_is_not_evaluable(client, tmp_path):
    textureless = np.zeros((96, 128), bool)
    textureless[:, 70:] = True  # the whole top level: uniform albedo, nothing to focus on
    upload, z_um, px_um = _upload_step(client, tmp_path, texture_seed=5, textureless=textureless)
    _upload_program(client, "upload-step")
    job = client.wait(client.run_program("upload-step", "u-2", upload=upload, z_um=z_um.tolist(),
                                         px_um=px_um).id)
    [height] = job.characteristics
    assert height.verdict == "not_evaluable" and job.verdict == "not_evaluable" and height.value is None


def test_a_run_on_an_uploaded_x3p_height_map_evaluates_it_as_it_is(client, tmp_path):
    # Another instrument's height map: a 12.5 um step on a tilted part, 0.05 um noise, a hole of invalid points.
    rng = np.random.default_rng(7)
    px_um = 1.25
    rows, cols = np.indices((80, 100), dtype=np.float64)
    height = 0.01 * cols * px_um + 0.004 * rows * px_um + np.where(cols >= 50, 12.5, 0.0)
    height += rng.normal(0.0, 0.05, height.shape)
    height[30:40, 10:20] = np.nan
    path = write_x3p(tmp_path / "part.x3p", height, px_um)
    upload = client.upload(path)
    assert upload.format == "x3p"
    regions = {"reference": {"shape": "rectangle", "x": 5.0, "y": 5.0, "width": 50.0, "height": 87.5},
               "measure": {"shape": "rectangle", "x": 70.0, "y": 5.0, "width": 50.0, "height": 87.5}}
    client.put_program("x3p-step", _definition(evaluation=[{"id": "step", "kind": "step_height", **regions}],
                                               tolerances={"step.height": {"nominal": 12.5, "lower": 12.4,
                                                                           "upper": 12.6, "unit": "um"}}))
    job = client.wait(client.run_program("x3p-step", "x-1", upload=upload.id).id)
    assert job.state == "succeeded", job.error
    [step] = job.characteristics
    # The textbook standard error of the step coefficient of z = c + h [measure] + a x + b y over the valid points
    # of both regions, at the noise's 0.05 um (0.0034 um: the shared tilt costs more than the 2800 points per level
    # gain); 5 %: the fit estimates the noise from ~5500 residuals, a 1 % sampling spread.
    reference = (rows >= 4) & (rows < 74) & (cols >= 4) & (cols < 44) & np.isfinite(height)
    measure = (rows >= 4) & (rows < 74) & (cols >= 56) & (cols < 96)
    used = reference | measure
    design = np.column_stack([np.ones(used.sum()), measure[used], cols[used], rows[used]])
    expected = 0.05 * np.sqrt(np.linalg.inv(design.T @ design)[1, 1])
    assert step.uncertainty == pytest.approx(expected, rel=0.05)
    assert abs(step.value - 12.5) < 4 * step.uncertainty and job.verdict == "ok"  # 4 sigma: p = 6e-5 by chance
    assert step.excluded_points == 100  # the hole lies in the reference region
    assert {r.name for r in client.results(job.id).items} == {"characteristics.json"}
    with pytest.raises(ApiError, match="z_um: upload .* is a height map with its own heights and spacing"):
        client.run_program("x3p-step", "x-2", upload=upload.id, z_um=[0, 1, 2])


def test_an_edit_makes_version_2_and_the_old_run_keeps_version_1(client, server, first_run):
    v1 = client.program("step-height", 1)
    with server.http() as http:
        same = http.put("/api/v1/programs/step-height", json=v1.definition.model_dump(mode="json"))
        assert same.status_code == 200 and same.json()["version"] == 1  # same content: no new version
        changed = http.put("/api/v1/programs/step-height", json=_definition(tolerances=_tolerance(29.8, 30.2)))
        assert changed.status_code == 201 and changed.headers["location"] == "/api/v1/programs/step-height/versions/2"
    v2 = client.program("step-height")
    assert v2.version == 2 and v2.sha256 != v1.sha256 and v2.source.startswith("api:")
    assert [p.version for p in client.program_versions("step-height").items] == [1, 2]
    assert client.program("step-height", 1) == v1  # versions are immutable

    old = client.job(first_run.id)
    assert (old.program.version, old.program.sha256) == (1, v1.sha256)
    new = client.wait(client.run_program("step-height", "4714").id)
    assert (new.program.version, new.program.sha256) == (2, v2.sha256)
    assert new.characteristics[0].lower == 29.8
    # An explicit version runs that version; a hash that is not the version's is refused.
    pinned = client.run_program("step-height", "4715", version=1)
    assert pinned.program.version == 1
    client.cancel(pinned.id)
    with server.http() as http:
        wrong = http.post("/api/v1/programs/step-height/runs", json={"serial": "1", "sha256": v1.sha256,
                                                                     "version": 2})
    assert wrong.status_code == 409 and wrong.json()["errors"][0]["field"] == "sha256"


def test_roles_admin_edits_operator_runs_viewer_reads(client, server):
    viewer = client.create_key("viewer", "quality screen").key
    operator = client.create_key("operator", "cell PLC").key
    with server.http(viewer) as http:
        assert http.get("/api/v1/programs/step-height").status_code == 200
        denied = http.post("/api/v1/programs/step-height/runs", json={"serial": "1"})
        assert denied.status_code == 403 and denied.json()["detail"].startswith("this needs the operator role")
    with server.http(operator) as http:
        for method, path in (("PUT", "/api/v1/programs/step-height"), ("POST", "/api/v1/programs")):
            answer = http.request(method, path, json={"name": "x", **_definition()} if method == "POST"
                                  else _definition())
            assert answer.status_code == 403 and "needs the admin role" in answer.json()["detail"]
        run = http.post("/api/v1/programs/step-height/runs", json={"serial": "op-1"})
        assert run.status_code == 202 and run.json()["kind"] == "program"
    client.wait(run.json()["id"])


BAD_DEFINITIONS = [
    (_definition(tolerances={"step.height": {"nominal": 30.0, "unit": "um"}}),
     "tolerances.step.height", "needs a lower or an upper limit"),
    (_definition(evaluation=[{"id": "step", "kind": "step_height",
                              "reference": {"shape": "rectangle", "x": 0, "y": 0, "width": 5, "height": 5},
                              "measure": {"shape": "rectangle", "x": 1}}]),
     "evaluation.0.measure.y", "Field required"),
    (_definition(evaluation=[{"id": "step", "kind": "roundness"}]),
     "evaluation.0.kind", "unknown kind 'roundness'; known: 'areal', 'step_height', 'flatness', 'distance', "
                          "'profile'"),
    (_definition(acquisition={"kind": "zsweep", "z_um": {"start": 0, "stop": 10, "step": 0}}),
     "acquisition.z_um.step", "Input should be greater than 0"),
    (_definition(acquisition={"kind": "zsweep", "z_um": [0, 5, 10], "outputs": ["eff"]}),
     "acquisition", "outputs ['eff'] lack 'sff': a program evaluates the dense height map"),
    (_definition(tolerances={}), "tolerances", "Dictionary should have at least 1 item after validation, not 0"),
    (_definition(tolerances={"pad.height": {"upper": 31.0, "unit": "um"}}), "tolerances",
     "'pad.height' names no evaluation step: characteristics are STEP_ID.NAME and the step ids are 'step'"),
    (_definition(evaluation=[]), "evaluation", "List should have at least 1 item after validation, not 0"),
    (_definition(evaluation=[_definition()["evaluation"][0]] * 2), "evaluation", "step id 'step' is used twice"),
]


@pytest.mark.parametrize("body,field,message", BAD_DEFINITIONS)
def test_bad_definitions_answer_422_naming_the_field(server, body, field, message):
    with server.http() as http:
        answer = http.put("/api/v1/programs/bad", json=body)
        assert answer.status_code == 422
        assert answer.json()["errors"][0] == {"field": field, "message": message}
        assert http.get("/api/v1/programs/bad").status_code == 404


def test_runs_that_cannot_start_are_refused_naming_the_field(client, server):
    far = _definition(acquisition={"kind": "zsweep", "z_um": {"start": 0, "stop": 90000, "step": 100}})
    client.put_program("far", far)
    with server.http() as http:
        cases = [("/api/v1/programs/far/runs", {"serial": "1"}, 422, "acquisition.z_um"),
                 ("/api/v1/programs/nope/runs", {"serial": "1"}, 404, "name"),
                 ("/api/v1/programs/step-height/runs", {"serial": "1", "version": 99}, 422, "version"),
                 ("/api/v1/programs/step-height/runs", {}, 422, "serial"),
                 ("/api/v1/programs/step-height/runs", {"serial": "1", "z_um": [0, 1, 2]}, 422, "body"),
                 ("/api/v1/jobs", {"kind": "program", "program": "nope", "serial": "1"}, 422, "program")]
        for path, body, status, field in cases:
            answer = http.post(path, json=body)
            assert (answer.status_code, answer.json()["errors"][0]["field"]) == (status, field), answer.json()
        far_run = http.post("/api/v1/programs/far/runs", json={"serial": "1"}).json()
    assert far_run["errors"][0]["message"] == ("program far v1: 775 height(s) outside the stage's travel "
                                               "-12500..12500 µm, e.g. 12600 µm")


def test_a_retried_run_with_the_same_idempotency_key_is_one_job(server):
    with server.http() as http:
        headers = {"Idempotency-Key": "mes-order-A-1020-4711"}
        first = http.post("/api/v1/programs/step-height/runs", json={"serial": "9"}, headers=headers)
        again = http.post("/api/v1/programs/step-height/runs", json={"serial": "9"}, headers=headers)
        other = http.post("/api/v1/programs/step-height/runs", json={"serial": "10"}, headers=headers)
    assert first.status_code == again.status_code == 202 and again.json()["id"] == first.json()["id"]
    assert again.headers["Idempotent-Replayed"] == "true" and other.status_code == 409


def _omm3d_run(server, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", "run", *args, "--server", server.url, "--key",
                           server.key], capture_output=True, text=True, timeout=120, cwd=REPO)


def test_cli_run_prints_the_table_and_exits_by_verdict(server, client, variants, tmp_path):
    ok = _omm3d_run(server, "step-height", "--serial", "cli-1", "--part", "bp-7702", "--context", "order=A-7",
                    "--out", str(tmp_path / "out"))
    assert ok.returncode == 0, ok.stderr
    header, row, overall = ok.stdout.splitlines()
    assert header.split() == ["characteristic", "value", "unit", "uncertainty", "nominal", "lower", "upper",
                              "verdict"]
    cells = row.split()
    assert cells[0] == "step.height" and cells[2] == "um" and cells[-1] == "ok"
    assert abs(float(cells[1]) - STEP_UM) / STEP_UM < 0.01  # as the HTTP test: the 1 % goal
    assert overall.startswith("overall: ok  (program step-height v")
    job_id = overall.rsplit("job ", 1)[1].split(")")[0]
    assert client.job(job_id).program.context == {"order": "A-7"}
    assert json.loads((tmp_path / "out" / "characteristics.json").read_text())["verdict"] == "ok"

    nok = _omm3d_run(server, "step-height-tight", "--serial", "cli-2")
    assert nok.returncode == 1 and nok.stdout.splitlines()[1].split()[-1] == "nok"
    assert nok.stdout.splitlines()[-1].startswith("overall: nok")

    not_evaluable = _omm3d_run(server, "step-height-short", "--serial", "cli-3")
    assert not_evaluable.returncode == 2
    assert "not evaluable:\n  step.height: " in not_evaluable.stdout
    assert "overall: not_evaluable" in not_evaluable.stdout

    unknown = _omm3d_run(server, "nope", "--serial", "cli-4")
    # One line naming the problem (its wording around the service's detail is the CLI's, docs/cli.md).
    [line] = [text for text in unknown.stderr.splitlines() if text.strip()]
    assert unknown.returncode == 2 and line.startswith("omm3d: ") and "name: no program 'nope'" in line
    malformed = _omm3d_run(server, "step-height", "--serial", "cli-5", "--context", "order")
    assert malformed.returncode == 2
    assert malformed.stderr.strip() == "omm3d: --context: expected KEY=VALUE like order=A-1020, got 'order'"


def test_openapi_documents_the_program_endpoints(server):
    with server.http() as http:
        schema = http.get("/api/v1/openapi.json").json()
    paths = schema["paths"]
    assert {"get", "post"} <= set(paths["/api/v1/programs"])
    assert {"get", "put"} <= set(paths["/api/v1/programs/{name}"])
    assert "get" in paths["/api/v1/programs/{name}/versions/{version}"]
    runs = paths["/api/v1/programs/{name}/runs"]["post"]
    assert {"202", "403", "404", "409", "422"} <= set(runs["responses"])
    assert "program" in json.dumps(schema["components"]["schemas"]["Job"])


def test_client_side_validation_stops_a_bad_definition_before_it_is_sent(client):
    with pytest.raises(ValueError, match="tolerances"):
        client.put_program("bad", _definition(tolerances={}))
    with pytest.raises(ApiError, match="404"):
        client.program("bad")


# -- a finished job evaluated again (the dashboard's saved step measurement) ----------------------------------------

def _strip(row: float, x0: float, x1: float, half_width_px: float = 1.5) -> dict:
    """A thin polygon along a horizontal profile line, as the dashboard sends a level it picked on the profile."""
    return {"shape": "polygon", "unit": "px", "points": [[x0, row - half_width_px], [x1, row - half_width_px],
                                                        [x1, row + half_width_px], [x0, row + half_width_px]]}


def test_a_finished_run_evaluated_again_is_kept_with_who_and_when(client, first_run):
    program = _definition()
    tight = _tolerance(30.5, 31.0)
    saved = client.evaluate_job(first_run.id, program["evaluation"], tolerances=tight, note="re-judged, tight")
    [height] = saved.characteristics
    [original] = first_run.characteristics
    # The same float32 heights and uncertainties, read back from depth.x3p (float64) and uncertainty.tiff
    # (float32): the fit gives the same number to float64 rounding.
    assert height.value == pytest.approx(original.value, rel=1e-9)
    assert height.uncertainty == pytest.approx(original.uncertainty, rel=1e-9)
    assert (height.verdict, saved.verdict) == ("nok", "nok")  # 30.5..31.0 excludes the step, as in the program
    assert saved.id == 1 and saved.job == first_run.id and saved.note == "re-judged, tight"
    assert saved.created_by == f"{client.me().id} (startup)"
    assert saved.height_map["uncertainty"] == "per point, from the focus curves"
    assert [e.model_dump() for e in client.evaluations(first_run.id)] == [saved.model_dump()]
    assert client.job(first_run.id).verdict == "ok"  # the run's own verdict stands


def test_a_profile_step_saved_as_the_dashboard_does_is_the_step_height(client, first_run, truth_um):
    # Level A on the base and B on the top along row 60, 3 px wide strips as the dashboard sends them.
    steps = [{"id": "ab", "kind": "step_height", "reference": _strip(60, 5, 65), "measure": _strip(60, 95, 155)}]
    saved = client.evaluate_job(first_run.id, steps, note="step A/B from the dashboard")
    [height] = saved.characteristics
    assert saved.verdict is None and height.verdict is None  # no tolerance: nothing judged
    # 2 x 180 points instead of the program's 2 x 6000, and neighbours correlated by the focus window: measured
    # errors +0.15..+0.30 um (0.5-1.0 %) over four runs, stated 1-sigma 0.86-0.95 um. Held to twice the measured
    # error and to the 95 % band of its own uncertainty, which must stay below the 2 um Z step.
    assert abs(height.value - truth_um) / truth_um < 0.02
    assert abs(height.value - truth_um) < 2 * height.uncertainty and height.uncertainty < 1.5
    assert height.valid_points > 300 and height.settings["reference"]["shape"] == "polygon"
    assert [e.id for e in client.evaluations(first_run.id)][-1] == saved.id


def test_evaluating_again_refuses_what_cannot_be_evaluated(client, server, first_run):
    client.put_program("step-height-mm", _definition(tolerances={"step.height": {"nominal": 0.03, "lower": 0.0297,
                                                                                 "upper": 0.0303, "unit": "mm"}}))
    failed = client.wait(client.run_program("step-height-mm", "4717").id)  # the unit mismatch fails the run
    assert failed.state == "failed"
    step = _definition()["evaluation"]
    overlapping = [{**step[0], "measure": step[0]["reference"]}]
    viewer = client.create_key("viewer", "evaluation reader").key
    cases = [
        (server.key, failed.id, {"evaluation": step}, 409,
         f"job_id: job {failed.id} has failed, not succeeded: there is no height map to evaluate"),
        (server.key, "j_000000000000", {"evaluation": step}, 404, "job_id: no job 'j_000000000000'"),
        (server.key, first_run.id, {"evaluation": overlapping}, 422,
         "evaluation[0].measure: overlaps the reference region by 6000 points"),
        (server.key, first_run.id, {"evaluation": step, "note": "evil \u202e txt"}, 422, None),
        (server.key, first_run.id, {"evaluation": step, "tolerances": {"typo.height": _tolerance(1, 2)["step.height"]}},
         422, None),
        (viewer, first_run.id, {"evaluation": step}, 403, None),
    ]
    before = len(client.evaluations(first_run.id))
    for key, job_id, body, status, detail in cases:
        with server.http(key) as http:
            answer = http.post(f"/api/v1/jobs/{job_id}/evaluations", json=body)
        assert answer.status_code == status, (body, answer.text)
        if detail is not None:
            assert answer.json()["detail"] == detail
    fields = {}
    with server.http() as http:
        for name, body in (("note", cases[3][2]), ("tolerances", cases[4][2])):
            fields[name] = http.post(f"/api/v1/jobs/{first_run.id}/evaluations", json=body).json()["errors"][0]["field"]
    assert fields["note"] == "note" and fields["tolerances"].startswith("tolerances")
    assert len(client.evaluations(first_run.id)) == before  # nothing kept from a refused request


def test_openapi_json_at_the_root_redirects_to_the_api_document(server):
    with server.http() as http:
        answer = http.get("/openapi.json")
        assert answer.status_code == 308 and answer.headers["location"] == "/api/v1/openapi.json"
        document = http.get("/openapi.json", follow_redirects=True).json()
    assert "/api/v1/jobs/{job_id}/evaluations" in document["paths"]
