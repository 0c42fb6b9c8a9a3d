"""The dashboard's forms and results for the frame job kinds, in Debian's Chromium through Selenium against real
servers: a burst on the small conventional head (vibrating, so the frames really move) with its enhanced image
and the plot of the registered offsets; on a small micro-lens-array head a snapshot refused before any calibration
(the API's 409 next to the form), an MLA calibration from its form and a snapshot reaching a height map.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import tifffile

from tests.dashboard_support import (browser, canvas_offset, choose, el, els, go, set_field, shot,  # noqa: F401
                                     sign_in, until)
from tests.test_api_burst import start_server as start_burst_server
from tests.test_api_lightfield import start_mla_server
from tests.test_api_support import wait_for

NO_CALIBRATION = "no MLA calibration: run a calibrate_mla job"  # the API's 409, shown as it is
MARKER_RGB = [24, 100, 171]  # service/static/js/offsets.js


@pytest.fixture(scope="module")
def burst_server(tmp_path_factory):
    server = start_burst_server(tmp_path_factory.mktemp("dash-burst"), 1.0)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def mla_server(tmp_path_factory):
    server = start_mla_server(tmp_path_factory.mktemp("dash-mla"))
    yield server
    server.stop()


def tabs_shown(driver) -> list[str]:
    return [t.get_attribute("data-kind") for t in els(driver, ".tabs [data-kind]") if t.is_displayed()]


def start_from_form(driver, server, kind: str, fields: dict, choices: dict | None = None) -> None:
    """Open the kind's form, fill it (CSS selector inside the form -> value) and press Start."""
    go(driver, server, "#/new", "new")
    until(driver, lambda d: el(d, f'.tabs [data-kind="{kind}"]').is_displayed(), what=f"the {kind} tab")
    el(driver, f'.tabs [data-kind="{kind}"]').click()
    for css, value in fields.items():
        set_field(driver, f"#job-form {css}", value)
    for css, value in (choices or {}).items():
        choose(driver, f"#job-form {css}", value)
    el(driver, "#job-form button[type=submit]").click()


def finished_job(driver, http, timeout_s: float = 60.0) -> dict:
    until(driver, lambda d: "#/queue/j_" in d.current_url, 30, "the queue page")
    job_id = driver.current_url.split("#/queue/")[-1]
    return wait_for(lambda: (j := http.get(f"/api/v1/jobs/{job_id}").json())["state"] not in ("queued", "running")
                    and j, timeout_s, f"job {job_id}")


def open_result(driver, server, job_id: str) -> None:
    go(driver, server, f"#/results/{job_id}", "results")
    until(driver, lambda d: el(d, "#page-results").get_attribute("data-ready") == "true", 30, "the results")


def report_rows(driver, table: str = "#report-table") -> dict[str, str]:
    return {r.get_attribute("data-key"): r.find_elements("css selector", "td")[1].text for r in els(driver, f"{table} tr")}


def test_burst_from_its_form_plots_the_registered_offsets(browser, burst_server):
    driver = browser
    sign_in(driver, burst_server, burst_server.key)
    go(driver, burst_server, "#/new", "new")
    until(driver, lambda d: "burst" in tabs_shown(d), what="the tabs for this head")
    # A conventional head: no light-field kinds on offer.
    assert tabs_shown(driver) == ["zsweep", "process", "reprocess", "burst"]
    start_from_form(driver, burst_server, "burst",
                    {'fieldset[data-for~="burst"] [name="z_um"]': 0, '[name="frames"]': 4, '[name="interval_s"]': 0.004},
                    {'[name="method"]': "bicubic", '[name="scale"]': "2", '[name="solve_scale"]': "2"})
    solve_message = '#job-form .field-error[data-field="solve_scale"]'
    until(driver, lambda d: el(d, solve_message).text, what="the solve scale's refusal")
    assert el(driver, solve_message).text == "applies to method 'classical', not 'bicubic'"
    choose(driver, '#job-form [name="solve_scale"]', "")
    el(driver, "#job-form button[type=submit]").click()
    with burst_server.http() as http:
        job = finished_job(driver, http)
        assert job["state"] == "succeeded", job
        assert job["spec"]["frames"] == 4 and job["spec"]["method"] == "bicubic"
        assert job["spec"]["interval_s"] == 0.004 and job["spec"]["z_um"] == 0
        report = http.get(f"{job['results_url']}/report.json").json()
    open_result(driver, burst_server, job["id"])
    until(driver, lambda d: d.execute_script("return document.getElementById('enhanced-image').naturalWidth") == 320,
          what="the enhanced image (2 x 160 px)")
    assert not el(driver, "#depth-canvas").is_displayed()  # no height results on a conventional head

    offsets = report["burst"]["registration"]["offsets_px"]
    assert max(abs(o["dx_px"]) + abs(o["dy_px"]) for o in offsets) > 0.2  # the vibration moved the frames
    rows = [[td.text for td in r.find_elements("css selector", "td")] for r in els(driver, "#offsets-table tbody tr")]
    assert rows == [[str(o["frame"]), f"{1000 * o['t_s']:.1f}", f"{o['dx_px']:.3f}", f"{o['dy_px']:.3f}"]
                    for o in offsets]
    assert el(driver, "#offsets-summary").text == (f"spread {report['burst']['registration']['spread_px']:.3f} px, "
                                                    f"RMS {report['burst']['registration']['rms_px']:.3f} px over 4 frames")
    plot = el(driver, "#offsets-plot")
    driver.execute_script("arguments[0].scrollIntoView()", plot)
    origin = [float(v) for v in plot.get_attribute("data-origin-css").split(",")]
    scale = float(plot.get_attribute("data-css-per-px"))
    ratio = driver.execute_script("return window.devicePixelRatio")
    for o in offsets:
        # The marker of each frame is where its offset says, on one scale for both axes (dy down).
        x, y = origin[0] + scale * o["dx_px"], origin[1] + scale * o["dy_px"]
        rgba = driver.execute_script("return Array.from(arguments[0].getContext('2d').getImageData("
                                     "arguments[1], arguments[2], 1, 1).data)", plot, round(x * ratio), round(y * ratio))
        assert rgba == MARKER_RGB + [255], (o, rgba)
    assert report_rows(driver)["Scale / method"] == "2× bicubic"
    shot(driver, "results-burst-1366x768")


def test_light_field_kinds_refused_then_calibrate_and_snapshot_from_their_forms(browser, mla_server):
    driver = browser
    sign_in(driver, mla_server, mla_server.key)
    go(driver, mla_server, "#/new", "new")
    until(driver, lambda d: "snapshot" in tabs_shown(d), what="the light-field tabs")
    assert tabs_shown(driver) == ["zsweep", "process", "reprocess", "snapshot", "burst", "calibrate_mla"]

    with mla_server.http() as http:
        before = http.get("/api/v1/jobs").json()["total"]
        start_from_form(driver, mla_server, "snapshot", {'[name="n_planes"]': 16})
        until(driver, lambda d: el(d, "#job-error").text, what="the refusal")
        assert el(driver, "#job-error").text == NO_CALIBRATION
        assert http.get("/api/v1/jobs").json()["total"] == before  # nothing was queued
        # The form keeps the API's word for a bad field too.
        set_field(driver, '#job-form [name="n_planes"]', 4)
        el(driver, "#job-form button[type=submit]").click()
        until(driver, lambda d: el(d, '#job-form .field-error[data-field="n_planes"]').text, what="the planes' message")
        assert el(driver, '#job-form .field-error[data-field="n_planes"]').text == "Input should be greater than or equal to 8"
        shot(driver, "new-snapshot-refused-1366x768")

        start_from_form(driver, mla_server, "calibrate_mla", {'fieldset[data-for~="calibrate_mla"] [name="frames"]': 2},
                        {'[name="packing"]': "auto"})
        calibration = finished_job(driver, http)
        assert calibration["state"] == "succeeded", calibration
        assert calibration["spec"]["frames"] == 2 and calibration["spec"]["packing"] == "auto"
        listing = http.get("/api/v1/calibrations/mla").json()
    open_result(driver, mla_server, calibration["id"])
    mine = listing["items"][0]
    assert mine["job"] == calibration["id"] and listing["current"] == mine["version"]
    assert el(driver, "#calibration-current").text == f"{mine['version']} is the current calibration."
    rows = report_rows(driver, "#calibration-table")
    grid = mine["grid"]
    assert rows["Pitch / px"] == f"{grid['pitch_px']:.3f}" and rows["Packing"] == grid["packing"] == "rectangular"
    assert rows["Rotation / °"] == f"{grid['rotation_deg']:.4f}"
    assert rows["Lenslets (lit)"] == f"{grid['lenslets']} ({grid['lit']})" and grid["lenslets"] > 100
    assert rows["Residual RMS / px"] == f"{grid['residual_rms_px']:.4f}"
    listed = els(driver, "#calibrations-list tbody tr")
    assert [r.get_attribute("data-version") for r in listed] == [mine["version"]]
    assert listed[0].text.endswith("current")
    shot(driver, "results-calibration-1366x768")

    start_from_form(driver, mla_server, "snapshot", {'[name="n_planes"]': 16, '[name="range_um.0"]': -30,
                                                     '[name="range_um.1"]': 90}, {'[name="cost"]': "variance"})
    with mla_server.http() as http:
        snap = finished_job(driver, http)
        assert snap["state"] == "succeeded", snap
        assert snap["spec"]["range_um"] == [-30, 90] and snap["spec"]["n_planes"] == 16
        assert snap["spec"]["cost"] == "variance"
        report = http.get(f"{snap['results_url']}/report.json").json()
        depth = tifffile.imread(io.BytesIO(http.get(f"{snap['results_url']}/depth.tiff").content))
    open_result(driver, mla_server, snap["id"])
    rows = report_rows(driver)
    assert rows["MLA calibration"] == mine["version"] and rows["Refocused planes"] == "16"
    assert rows["Plane picked by"] == "variance"
    assert rows["Valid fraction"] == f"{100 * report['lightfield']['valid_fraction']:.1f} %"
    # The readout under the cursor is the map's own height, at the light-field grid's lateral position.
    lf = report["lightfield"]
    row, col = map(int, np.argwhere(np.isfinite(depth))[len(np.argwhere(np.isfinite(depth))) // 2])
    from selenium.webdriver.common.action_chains import ActionChains

    canvas = el(driver, "#depth-overlay")
    offset = canvas_offset(driver, canvas, col, row, depth.shape[1], depth.shape[0])
    ActionChains(driver).move_to_element_with_offset(canvas, *offset).perform()
    until(driver, lambda d: "z " in el(d, "#cursor-readout").text, what="the height readout")
    text = el(driver, "#cursor-readout").text
    x_um, y_um = lf["origin_um"][0] + col * lf["px_um"], lf["origin_um"][1] + row * lf["px_um"]
    assert text == f"x {col} px, y {row} px ({x_um:.1f}, {y_um:.1f} µm): z {depth[row, col]:.2f} µm", text
    shot(driver, "results-snapshot-1366x768")


def test_an_operator_is_offered_the_kinds_of_this_head(browser, burst_server):
    # The optics come from the instrument status, which every key may read, so an operator's tabs are filtered too.
    with burst_server.http() as http:
        key = http.post("/api/v1/keys", json={"role": "operator", "label": "frames operator"}).json()["key"]
        assert http.get("/api/v1/instrument", headers={"X-API-Key": key}).json()["optics_kind"] == "microscope"
    sign_in(browser, burst_server, key)
    go(browser, burst_server, "#/new", "new")
    until(browser, lambda d: tabs_shown(d) == ["zsweep", "process", "reprocess", "burst"], what="the head's tabs")
