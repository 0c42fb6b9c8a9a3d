"""The operator's dashboard in a real browser: Debian's Chromium headless, driven by Selenium, against a real
omm3d server on loopback with the simulated instrument (a small head looking at a 30 µm step).

The issue's "Done when" list is the plan: sign in, start a Z-sweep, watch its progress reach 100 %, open the
result, read a height under the cursor that matches the simulator's ground truth, draw a profile across the step
and read the step height, press the emergency stop during a second job and see it fail with the reason. Besides:
roles, the API's validation messages next to the fields, the instrument panel, cancel and history, the 3D view,
downloads, and the layout at laptop and tablet sizes. Screenshots go to test-artifacts/screenshots/ (git-ignored).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import tifffile

from tests import test_api_jobs
from tests.dashboard_support import (browser, canvas_offset, choose, console_errors, drag, el, els, go,  # noqa: F401
                                     layout_fits, role_keys, set_field, shot, sign_in, signed_out, until)
from tests.test_api_support import REPO, ServerProcess, wait_for, write_config

STEP_UM = test_api_jobs.STEP_UM
truth_um = test_api_jobs.truth_um  # the fixture: the simulator's ground truth for this module's server
ESTOP_REASON = "emergency stop pressed on the dashboard"  # what service/static/js/app.js sends


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("dashboard")
    srv = ServerProcess(root / "data", write_config(root / "head.toml", "step", STEP_UM)).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def keys(server):
    return role_keys(server, "dashboard")


@pytest.fixture(scope="module")
def api(server, keys):
    with server.http(keys["operator"]) as http:
        yield http


# -- helpers -------------------------------------------------------------------------------------------------------
def record_progress(driver) -> None:
    """Remember every value the progress bars of the queue take (they may move faster than the test polls)."""
    driver.execute_script("""
        window.seenProgress = [];
        new MutationObserver(() => {
          for (const row of document.querySelectorAll('#active-jobs tr')) {
            const label = row.querySelector('.pct');
            if (label) window.seenProgress.push([row.dataset.job, row.querySelector('progress').value, label.textContent]);
          }
        }).observe(document.getElementById('active-jobs'), {subtree: true, childList: true, characterData: true,
                                                             attributes: true});""")


def submit_zsweep(driver, server, *, start, stop, step, settle_s=None) -> str:
    """Fill the Z-sweep form, start it; returns the job id the queue page shows."""
    go(driver, server, "#/new", "new")
    el(driver, '.tabs [data-kind="zsweep"]').click()
    set_field(driver, '[name="z_um.start"]', start)
    set_field(driver, '[name="z_um.stop"]', stop)
    set_field(driver, '[name="z_um.step"]', step)
    if settle_s is not None:
        set_field(driver, '[name="settle_s"]', settle_s)
    el(driver, "#job-form button[type=submit]").click()
    until(driver, lambda d: d.current_url.split("#/queue/")[-1].startswith("j_"), what="the queue page")
    return driver.current_url.split("#/queue/")[-1]


def touch_drag(driver, element, start: tuple[int, int], end: tuple[int, int], steps: int = 8) -> None:
    """A one-finger swipe, as on a tablet (touch pointer events, not mouse ones)."""
    from selenium.webdriver.common.actions import interaction
    from selenium.webdriver.common.actions.action_builder import ActionBuilder
    from selenium.webdriver.common.actions.pointer_input import PointerInput

    actions = ActionBuilder(driver, mouse=PointerInput(interaction.POINTER_TOUCH, "finger"))
    finger = actions.pointer_action
    finger.move_to(element, *start).pointer_down()
    for i in range(1, steps + 1):
        finger.move_to(element, round(start[0] + (end[0] - start[0]) * i / steps),
                       round(start[1] + (end[1] - start[1]) * i / steps))
    finger.pointer_up()
    actions.perform()


# -- the measurement through the dashboard -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def measured(browser, server, keys, api):
    """Sign in as operator, start a Z-sweep across the step from the form, follow it on the queue page."""
    sign_in(browser, server, keys["operator"])
    shot(browser, "instrument-1366x768")
    job_id = submit_zsweep(browser, server, start=-6, stop=36, step=2, settle_s=0.05)
    record_progress(browser)
    row = f'#active-jobs tr[data-job="{job_id}"]'
    until(browser, lambda d: "succeeded" in el(d, f"{row} .state").text, 60, "the Z-sweep to succeed")
    shot(browser, "queue-1366x768")
    seen = browser.execute_script("return window.seenProgress")
    return {"id": job_id, "seen": [s for s in seen if s[0] == job_id], "row_text": el(browser, row).text,
            "job": api.get(f"/api/v1/jobs/{job_id}").json()}


@pytest.fixture(scope="module")
def depth_um(api, measured):
    answer = api.get(f"/api/v1/jobs/{measured['id']}/results/depth.tiff")
    assert answer.status_code == 200
    path = Path(REPO / "test-artifacts" / f"{measured['id']}-depth.tiff")
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(answer.content)
    return tifffile.imread(path)


@pytest.fixture
def results_page(browser, server, measured):
    go(browser, server, f"#/results/{measured['id']}", "results")
    until(browser, lambda d: el(d, "#page-results").get_attribute("data-ready") == "true", 30, "the results")
    return browser


def test_zsweep_progress_reaches_100_percent_from_the_events(measured):
    assert measured["job"]["state"] == "succeeded", measured["job"]["error"]
    fractions = [value for _, value, _ in measured["seen"]]
    # Slice by slice: the bar went through many values in order, from the events, and ended full.
    assert len(set(fractions)) >= 10, measured["seen"]
    assert fractions == sorted(fractions)
    assert fractions[-1] == 1.0
    labels = [label for _, _, label in measured["seen"]]
    assert any(re.fullmatch(r"\d+ % acquiring \d+/22", label) for label in labels), labels
    assert "100 % done 22/22" in measured["row_text"] and "Open result" in measured["row_text"]


def test_height_under_the_cursor_matches_the_ground_truth(results_page, depth_um, truth_um):
    from selenium.webdriver.common.action_chains import ActionChains

    driver = results_page
    overlay = el(driver, "#depth-overlay")
    height, width = depth_um.shape
    checked = 0
    for col, row in [(30, 60), (130, 60), (120, 20), (40, 100)]:
        if not np.isfinite(depth_um[row, col]):
            continue
        ActionChains(driver).move_to_element_with_offset(overlay, *canvas_offset(driver, overlay, col, row, width,
                                                                                 height)).perform()
        text = until(driver, lambda d: el(d, "#cursor-readout").text if "z " in el(d, "#cursor-readout").text
                     else None, what="the height readout")
        # "± σ" where the job wrote uncertainty.tiff (tests/test_dashboard_programs.py checks that part).
        found = re.fullmatch(r"x (\d+) px, y (\d+) px \(([\d.]+), ([\d.]+) µm\): z (-?[\d.]+)(?: ± [\d.]+)? µm",
                             text)
        assert found, text
        x, y, z = int(found[1]), int(found[2]), float(found[5])
        assert abs(x - col) <= 1 and abs(y - row) <= 1, (text, col, row)
        # Exactly the file's value there (two decimals shown), and that is the surface's true height.
        assert z == pytest.approx(float(depth_um[y, x]), abs=0.006)
        assert abs(z - truth_um[y, x]) < 1.0, (text, truth_um[y, x])
        checked += 1
    assert checked >= 3
    shot(driver, "results-1366x768")


def test_profile_across_the_step_reads_the_step_height_and_saves_it(results_page, depth_um, truth_um, api, measured):
    driver = results_page
    overlay = el(driver, "#depth-overlay")
    height, width = depth_um.shape
    row = 60
    drag(driver, overlay, canvas_offset(driver, overlay, 8, row, width, height),
         canvas_offset(driver, overlay, 152, row, width, height))
    until(driver, lambda d: "µm long" in el(d, "#profile-readout").text, what="the profile")
    assert re.search(r"Profile \(8, 60\) → \(15[12], 60\) px", el(driver, "#profile-readout").text)
    plot = el(driver, "#profile-plot")
    plot_w = plot.size["width"]
    # Level A on the lower part (left of the edge near column 80), level B on the top of the step.
    drag(driver, plot, (round(-0.36 * plot_w), 0), (round(-0.12 * plot_w), 0))
    drag(driver, plot, (round(0.14 * plot_w), 0), (round(0.42 * plot_w), 0))
    text = until(driver, lambda d: el(d, "#step-readout").text if "Step height" in el(d, "#step-readout").text
                 else None, what="the step height")
    found = re.match(r"Step height B − A: (-?[\d.]+) µm\. level A (-?[\d.]+) µm \(median of (\d+) points.*"
                     r"level B (-?[\d.]+) µm \(median of (\d+) points", text)
    assert found, text
    step, level_a, n_a, level_b, n_b = (float(found[1]), float(found[2]), int(found[3]), float(found[4]),
                                        int(found[5]))
    assert n_a >= 15 and n_b >= 15, text
    assert abs(level_a - float(np.median(truth_um[row, 10:70]))) < 1.0, text
    assert abs(level_b - float(np.median(truth_um[row, 90:150]))) < 1.0, text
    assert abs(step - STEP_UM) < 0.03 * STEP_UM, text
    assert step == pytest.approx(level_b - level_a, abs=0.011)
    shot(driver, "results-profile-1366x768")

    # Saved with the job: the service fits the two strips together and keeps who saved it.
    el(driver, "#step-save").click()
    cells = until(driver, lambda d: [c.text for c in els(d, "#saved-evaluations tbody tr:last-child td")] or None,
                  what="the saved measurement")
    [saved] = api.get(f"/api/v1/jobs/{measured['id']}/evaluations").json()["items"][-1:]
    [height] = saved["characteristics"]
    assert saved["note"] == "step A/B from the dashboard" and saved["created_by"].endswith("(dashboard operator)")
    assert [r["shape"] for r in (height["settings"]["reference"], height["settings"]["measure"])] == ["polygon"] * 2
    # The strips lie on the levels picked (3 px wide, about 55 px long each): the fit's step is within the 3 %
    # the median readout is held to, and each strip holds the valid points of its stretch of the line.
    assert abs(height["value"] - STEP_UM) < 0.03 * STEP_UM and height["valid_points"] >= 2 * 3 * 15
    assert cells[0] == str(saved["id"]) and cells[2] == saved["created_by"] and cells[3] == saved["note"]
    assert cells[4].startswith("step.height ") and cells[4].endswith(" µm") and "±" in cells[4]


def test_result_page_shows_image_cloud_report_and_downloads(results_page, api, measured):
    driver = results_page
    job_id = measured["id"]
    report = api.get(f"/api/v1/jobs/{job_id}/results/report.json").json()
    until(driver, lambda d: d.execute_script("return document.getElementById('aif-image').naturalWidth") == 160,
          what="the all-in-focus image")
    rows = {r.find_element("css selector", "td").text: r.text for r in els(driver, "#report-table tr")}
    assert f"{100 * report['sff']['valid_fraction']:.1f} %" in rows["Valid fraction"]
    assert rows["Slices"].endswith(" 22")
    assert f"{report['step_height']['step_height_um']:.2f}" in rows["Step height / µm"] if "step_height" in report \
        else "Step height / µm" not in rows

    cloud = el(driver, "#cloud-canvas")
    driver.execute_script("arguments[0].scrollIntoView()", cloud)
    painted = "return Array.from(arguments[0].getContext('2d').getImageData(0, 0, arguments[0].width, " \
              "arguments[0].height).data).filter((v, i) => i % 4 === 3 && v).length"
    before = driver.execute_script("return arguments[0].toDataURL()", cloud)
    assert driver.execute_script(painted, cloud) > 2000  # thousands of points drawn
    drag(driver, cloud, (-60, 0), (60, 30))
    assert driver.execute_script("return arguments[0].toDataURL()", cloud) != before  # it turned
    shot(driver, "results-3d-1366x768")

    names = [a.text for a in els(driver, "#downloads a")]
    assert {"depth.tiff", "points.ply", "report.json", "all_in_focus.png", "edges.ply"} <= set(names) or \
        {"depth.tiff", "points.ply", "report.json", "all_in_focus.png"} <= set(names)
    link = next(a for a in els(driver, "#downloads a") if a.text == "points.ply")
    link.click()
    target = driver.downloads / "points.ply"
    wait_for(lambda: target.exists() and target.stat().st_size > 0, 20, "the download")
    listed = {r["name"]: r for r in api.get(f"/api/v1/jobs/{job_id}/results").json()["items"]}
    wait_for(lambda: hashlib.sha256(target.read_bytes()).hexdigest() == listed["points.ply"]["sha256"], 10,
             "the complete download")
    assert not console_errors(driver)


def test_emergency_stop_during_a_job_fails_it_with_the_reason(browser, server, keys, api, measured):
    sign_in(browser, server, keys["operator"])
    job_id = submit_zsweep(browser, server, start=0, stop=60, step=1, settle_s=0.2)
    row = f'#active-jobs tr[data-job="{job_id}"]'
    until(browser, lambda d: re.search(r"acquiring [1-9]\d*/61", el(d, f"{row} .pct").text), 30, "acquisition")
    try:
        el(browser, "#estop").click()
        until(browser, lambda d: "failed" in el(d, f"{row} .state").text, 15, "the job to fail")
        assert ESTOP_REASON in el(browser, f"{row} .state").text
        until(browser, lambda d: el(d, "#stop-banner").is_displayed(), 5, "the latched-stop banner")
        assert ESTOP_REASON in el(browser, "#stop-reason").text
        shot(browser, "emergency-stop-1366x768")
        job = api.get(f"/api/v1/jobs/{job_id}").json()
        assert job["state"] == "failed" and ESTOP_REASON in job["error"]
        assert 0 < job["progress"]["done"] < 61
        status = api.get("/api/v1/instrument").json()
        assert status["emergency_stopped"] and not any(c["on"] for c in status["light"].values())
        # The history shows it too, with the reason.
        choose(browser, '#history-filter [name="state"]', "failed")
        until(browser, lambda d: any(r.get_attribute("data-job") == job_id and ESTOP_REASON in r.text
                                     for r in els(d, "#history-jobs tr")), 10, "the failed job in the history")
        el(browser, "#stop-reset").click()
        until(browser, lambda d: not el(d, "#stop-banner").is_displayed(), 10, "the stop to be released")
        # Its page says why, and shows no height map (the previous result's must not linger there).
        go(browser, server, f"#/results/{job_id}", "results")
        until(browser, lambda d: el(d, "#page-results").get_attribute("data-ready") == "true", 30)
        status_line = el(browser, "#res-status").text
        assert status_line.startswith("zsweep · failed: ") and ESTOP_REASON in status_line
        assert not el(browser, "#depth-canvas").is_displayed() and not el(browser, "#cloud-canvas").is_displayed()
    finally:
        api.post("/api/v1/instrument/reset")
    assert not api.get("/api/v1/instrument").json()["emergency_stopped"]


# -- access, forms, instrument, queue ------------------------------------------------------------------------------
def test_sign_in_refuses_a_bad_key_and_the_role_decides_the_controls(browser, server, keys):
    signed_out(browser, server)
    until(browser, lambda d: el(d, "#page-signin").is_displayed())
    assert not el(browser, "#estop").is_enabled() and not el(browser, "#nav").is_displayed()
    el(browser, "#signin-key").send_keys("omm3d_00000000_wrong")
    el(browser, "#signin-form button[type=submit]").click()
    until(browser, lambda d: el(d, "#signin-error").text == "unknown API key", what="the refusal")
    shot(browser, "signin-1366x768")

    sign_in(browser, server, keys["viewer"])
    assert el(browser, "#who").text.startswith("key ") and "· viewer" in el(browser, "#who").text
    assert not el(browser, "#estop").is_enabled()
    go(browser, server, "#/new", "new")
    assert not el(browser, "#job-form button[type=submit]").is_enabled()
    go(browser, server, "#/instrument", "instrument")
    assert not el(browser, "#home").is_enabled() and not el(browser, "#jog-up").is_enabled()
    # A viewer still sees the camera.
    until(browser, lambda d: d.execute_script("return document.getElementById('live-image').naturalWidth") == 160,
          what="a snapshot")

    sign_in(browser, server, keys["operator"])
    assert "· operator" in el(browser, "#who").text
    assert el(browser, "#estop").is_enabled() and el(browser, "#home").is_enabled()
    go(browser, server, "#/new", "new")
    assert el(browser, "#job-form button[type=submit]").is_enabled()


def test_the_apis_validation_messages_appear_next_to_the_fields(browser, server, keys, api):
    sign_in(browser, server, keys["operator"])
    before = api.get("/api/v1/jobs").json()["total"]
    go(browser, server, "#/new", "new")
    set_field(browser, '#job-form [name="z_um.step"]', 0)
    set_field(browser, '#job-form [name="exposure_us"]', -5)
    el(browser, "#job-form button[type=submit]").click()
    until(browser, lambda d: el(d, '#job-form .field-error[data-field="z_um.step"]').text, what="the step's message")
    assert el(browser, '#job-form .field-error[data-field="z_um.step"]').text == "Input should be greater than 0"
    assert el(browser, '#job-form .field-error[data-field="exposure_us"]').text == "Input should be greater than 0"
    assert "invalid" in el(browser, '#job-form [name="z_um.step"]').get_attribute("class")

    set_field(browser, '#job-form [name="z_um.step"]', 4)
    el(browser, '#job-form [name="exposure_us"]').clear()
    set_field(browser, '#job-form [name="z_um.stop"]', 20000)
    el(browser, "#job-form button[type=submit]").click()
    z_message = '#job-form .field-error[data-field="z_um"]'
    until(browser, lambda d: el(d, z_message).text, what="the slice-count message")
    assert el(browser, z_message).text == "the range gives 5001 slices; at most 1000 are allowed"
    assert el(browser, '#job-form .field-error[data-field="z_um.step"]').text == ""
    assert el(browser, '#job-form .field-error[data-field="exposure_us"]').text == ""

    set_field(browser, '#job-form [name="z_um.step"]', 100)
    el(browser, "#job-form button[type=submit]").click()
    until(browser, lambda d: "travel" in el(d, z_message).text, what="the travel message")
    assert el(browser, z_message).text == "75 height(s) outside the stage's travel -12500..12500 µm, e.g. 12600 µm"
    shot(browser, "new-measurement-errors-1366x768")
    assert api.get("/api/v1/jobs").json()["total"] == before  # nothing was queued


def test_process_an_upload_and_reprocess_a_job_from_their_forms(browser, server, keys, api, measured, tmp_path):
    sign_in(browser, server, keys["operator"])
    go(browser, server, "#/new", "new")
    el(browser, '.tabs [data-kind="process"]').click()
    notes = tmp_path / "notes.txt"
    notes.write_text("not a stack")
    el(browser, '#job-form [name="file"]').send_keys(str(notes))
    set_field(browser, '#job-form [name="z_um"]', "0:6:2")
    el(browser, "#job-form button[type=submit]").click()
    file_message = '#job-form .field-error[data-field="file"]'
    until(browser, lambda d: el(d, file_message).text, what="the upload's refusal")
    assert el(browser, file_message).text == "not a TIFF, .npy or X3P file (unrecognised first bytes)"

    stack = test_api_jobs._cap_stack()
    path = tmp_path / "stack.tiff"
    tifffile.imwrite(path, stack.stack)
    el(browser, '#job-form [name="file"]').clear()
    el(browser, '#job-form [name="file"]').send_keys(str(path))
    set_field(browser, '#job-form [name="z_um"]', "-4:20:2")  # 13 heights for 15 slices
    set_field(browser, '#job-form [name="px_um"]', stack.px_um)
    el(browser, "#job-form button[type=submit]").click()
    z_message = '#job-form fieldset[data-for="process"] .field-error[data-field="z_um"]'
    until(browser, lambda d: el(d, z_message).text, what="the heights' refusal")
    assert el(browser, z_message).text == "13 heights given for an upload of 15 slices"
    set_field(browser, '#job-form [name="z_um"]', "-4:24:2")
    el(browser, "#job-form button[type=submit]").click()
    until(browser, lambda d: "#/queue/j_" in d.current_url, 30, "the queue page")
    job_id = browser.current_url.split("#/queue/")[-1]
    wait_for(lambda: api.get(f"/api/v1/jobs/{job_id}").json()["state"] == "succeeded", 60, "the process job")
    assert api.get(f"/api/v1/jobs/{job_id}").json()["spec"]["z_um"] == {"start": -4.0, "stop": 24.0, "step": 2.0}

    go(browser, server, "#/new", "new")
    el(browser, '.tabs [data-kind="reprocess"]').click()
    choose(browser, '#job-form [name="job"]', measured["id"])
    set_field(browser, '#job-form [name="processing.window_px"]', 4)
    el(browser, "#job-form button[type=submit]").click()
    window_message = '#job-form .field-error[data-field="processing.window_px"]'
    until(browser, lambda d: el(d, window_message).text, what="the window's refusal")
    assert el(browser, window_message).text == "must be odd, got 4"
    set_field(browser, '#job-form [name="processing.window_px"]', 7)
    choose(browser, '#job-form [name="processing.aggregation"]', "afva")
    set_field(browser, '#job-form [name="processing.afva_epochs"]', 1)
    el(browser, "#job-form button[type=submit]").click()
    until(browser, lambda d: "#/queue/j_" in d.current_url, 30, "the queue page")
    job = wait_for(lambda: (j := api.get(f"/api/v1/jobs/{browser.current_url.split('#/queue/')[-1]}").json())
                   ["state"] == "succeeded" and j, 120, "the reprocess job")
    assert job["spec"]["job"] == measured["id"]
    assert {k: job["spec"]["processing"][k] for k in ("window_px", "aggregation", "afva_epochs")} == \
        {"window_px": 7, "aggregation": "afva", "afva_epochs": 1}


def test_instrument_panel_homes_moves_jogs_and_sets_light_and_camera(browser, server, keys, api):
    sign_in(browser, server, keys["operator"])
    go(browser, server, "#/instrument", "instrument")
    el(browser, "#home").click()
    until(browser, lambda d: "referenced" in el(d, "#stage-flags").text
          and "not referenced" not in el(d, "#stage-flags").text, 30, "the stage to be referenced")
    set_field(browser, "#move-z", 120)
    el(browser, "#move-form button[type=submit]").click()
    until(browser, lambda d: abs(float(el(d, "#stage-pos").text) - 120.0) < 0.1, 30, "the stage at 120 µm")
    set_field(browser, "#jog-step", 15)
    el(browser, "#jog-down").click()
    until(browser, lambda d: abs(float(el(d, "#stage-pos").text) - 105.0) < 0.2, 30, "the stage at 105 µm")
    assert abs(api.get("/api/v1/instrument").json()["stage"]["position_um"] - 105.0) < 0.2

    set_field(browser, "#move-z", 99999)
    el(browser, "#move-form button[type=submit]").click()
    until(browser, lambda d: el(d, '#page-instrument .field-error[data-field="z_um"]').text, what="the refusal")
    assert "outside the stage's travel" in el(browser, '#page-instrument .field-error[data-field="z_um"]').text

    set_field(browser, '#light-channels [name="light.A"]', 40)
    el(browser, "#light-form button[type=submit]").click()
    wait_for(lambda: api.get("/api/v1/instrument").json()["light"]["A"] == {"on": True, "intensity_pct": 40.0},
             10, "light A at 40 %")
    set_field(browser, "#cam-exposure", 2500)
    el(browser, "#camera-form button[type=submit]").click()
    wait_for(lambda: api.get("/api/v1/instrument").json()["camera"]["settings"]["exposure_us"] == 2500, 10,
             "the exposure")
    until(browser, lambda d: d.execute_script("return document.getElementById('live-image').naturalWidth") == 160,
          what="a snapshot")
    shot(browser, "instrument-lit-1366x768")
    # The light's inputs follow the instrument when someone else changes it.
    api.post("/api/v1/instrument/light", json={"channels": {"A": 10}})
    until(browser, lambda d: el(d, '#light-channels [name="light.A"]').get_attribute("value") == "10", 10,
          "the light's input to follow")
    el(browser, "#save-frame").click()
    frame = browser.downloads / "snapshot.png"
    wait_for(lambda: frame.exists() and frame.stat().st_size > 100, 20, "the saved frame")
    assert cv2.imread(str(frame), cv2.IMREAD_UNCHANGED).shape == (120, 160)


def test_queue_cancels_jobs_and_filters_the_history(browser, server, keys, api):
    sign_in(browser, server, keys["operator"])
    first = api.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": {"start": 0, "stop": 40, "step": 1},
                                           "settle_s": 0.2}).json()["id"]
    second = api.post("/api/v1/jobs", json={"kind": "zsweep", "z_um": [0, 5, 10, 15]}).json()["id"]
    go(browser, server, "#/queue", "queue")
    until(browser, lambda d: len(els(d, f'#active-jobs tr[data-job="{second}"]')) == 1, 10, "the queued job")
    assert el(browser, f'#active-jobs tr[data-job="{second}"] .state').text == "queued"
    shot(browser, "queue-busy-1366x768")
    for job_id in (second, first):
        el(browser, f'#active-jobs tr[data-job="{job_id}"] .cancel').click()
        wait_for(lambda job_id=job_id: api.get(f"/api/v1/jobs/{job_id}").json()["state"] == "cancelled", 20,
                 f"{job_id} cancelled")
    choose(browser, '#history-filter [name="state"]', "cancelled")
    until(browser, lambda d: {first, second} <= {r.get_attribute("data-job") for r in els(d, "#history-jobs tr")},
          10, "the cancelled jobs in the history")
    # Read through `until`: the history re-renders as the queue's events arrive, so a row found a moment ago may
    # be stale by the time its text is read (seen under load).
    until(browser, lambda d: all("cancelled" in r.text for r in els(d, "#history-jobs tr")), 10,
          "only cancelled jobs in the filtered history")
    choose(browser, '#history-filter [name="state"]', "succeeded")
    until(browser, lambda d: all("succeeded" in r.text for r in els(d, "#history-jobs tr")), 10, "succeeded only")
    until(browser, lambda d: not {first, second} & {r.get_attribute("data-job") for r in els(d, "#history-jobs tr")},
          10, "the cancelled jobs out of the succeeded history")


# -- layout and isolation ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("width, height, name", [(1366, 768, "laptop"), (1024, 768, "tablet-landscape"),
                                                 (768, 1024, "tablet-portrait")])
def test_pages_fit_laptop_and_tablet_screens_with_the_stop_in_reach(browser, server, keys, measured, width,
                                                                    height, name):
    sign_in(browser, server, keys["operator"])
    browser.set_window_size(width, height)
    try:
        for hash_, section in [("#/instrument", "instrument"), ("#/new", "new"), ("#/queue", "queue"),
                               (f"#/results/{measured['id']}", "results")]:
            go(browser, server, hash_, section)
            if section == "results":
                until(browser, lambda d: el(d, "#page-results").get_attribute("data-ready") == "true", 30)
            layout_fits(browser, section)
            if section == "results" and name.startswith("tablet"):
                # With a finger: draw a profile across the map.
                overlay = el(browser, "#depth-overlay")
                browser.execute_script("arguments[0].scrollIntoView()", overlay)
                size = overlay.size
                touch_drag(browser, overlay, (round(-0.4 * size["width"]), 0), (round(0.4 * size["width"]), 0))
                until(browser, lambda d: "µm long" in el(d, "#profile-readout").text, 10, "a profile drawn by touch")
                browser.execute_script("window.scrollTo(0, 0)")
            shot(browser, f"{section}-{name}-{width}x{height}")
    finally:
        browser.set_window_size(1366, 768)


def test_the_dashboard_loads_nothing_from_elsewhere(browser, server, keys, measured):
    sign_in(browser, server, keys["operator"])
    go(browser, server, f"#/results/{measured['id']}", "results")
    until(browser, lambda d: el(d, "#page-results").get_attribute("data-ready") == "true", 30)
    resources = browser.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    assert resources and all(name.startswith(server.url + "/") for name in resources), resources
    assert not console_errors(browser)


def test_static_files_are_served_beside_the_api(server):
    with httpx.Client(base_url=server.url, timeout=10) as http:
        page = http.get("/")
        assert page.status_code == 200 and "<title>omm3d dashboard</title>" in page.text
        assert "default-src 'self'" in page.headers["content-security-policy"]
        assert http.get("/js/app.js").headers["content-type"].startswith(("text/javascript", "application/javascript"))
        # The API keeps its own answers: JSON errors, keys required — before anything else, so a client without a
        # key learns nothing of the API's routes (docs/security.md); with one, an unknown route is a JSON 404.
        assert http.get("/api/v1/nope").status_code == 401 and http.get("/api/v1/jobs").status_code == 401
        missing = http.get("/api/v1/nope", headers={"X-API-Key": server.key})
        assert missing.status_code == 404 and missing.json()["detail"] == "Not Found"
        assert http.get("/no-such-page.html").status_code == 404
