"""The GenICam backend, for real through harvesters against viky.cti (the GenTL producer in the genicam wheel).

viky offers three simulated cameras (serials "0", "1", "2") with Mono8, Width/Height 100..800 and
AcquisitionFrameRate 1..200 Hz, and no ExposureTime, Gain, trigger or offsets, so those paths are exercised as
"feature missing". A GenTL producer serves one process, so every camera here shares the module's harvester;
each test opens and closes its own cameras and the harvester is released after the last close.
"""

from __future__ import annotations

import math
import re
import signal
import threading
import time

import numpy as np
import pytest

from drivers.camera.base import Roi
from drivers.camera.genicam import (
    GenicamCamera,
    GenicamDevice,
    _copy_image,
    _select,
    bundled_cti,
    enumerate_devices,
    harvester_for,
)
from drivers.errors import ConnectionLost, DeviceError, DeviceTimeout, FeatureNotSupported, NotConnected, ProtocolError
from drivers.link import LinkState

CTI = bundled_cti()
FAST_HZ = 200.0


@pytest.fixture
def camera():
    cam = GenicamCamera(CTI, device="0", timeout_s=2.0)
    cam.open()
    cam.set_feature("AcquisitionFrameRate", FAST_HZ)
    yield cam
    cam.close()
    assert harvester_for(CTI) is None, "the last close must release the producer"


# -- finding devices -----------------------------------------------------------------------------------------
def test_enumerate_lists_the_three_viky_cameras():
    devices = enumerate_devices(CTI)
    assert [(d.index, d.serial, d.device_id) for d in devices] == [
        (0, "0", "VikyTL_DEV_red"), (1, "1", "VikyTL_DEV_green"), (2, "2", "VikyTL_DEV_blue")]
    assert {d.model for d in devices} == {"Viky"}
    assert harvester_for(CTI) is None


@pytest.mark.parametrize("device, serial, device_id", [
    ("1", "1", "VikyTL_DEV_green"),               # serial
    ("VikyTL_DEV_blue", "2", "VikyTL_DEV_blue"),  # device id
])
def test_open_by_serial_and_by_id(device, serial, device_id):
    with GenicamCamera(CTI, device=device) as cam:
        info = cam.info()
        assert (info.serial, info.device_id) == (serial, device_id)
        assert (info.sensor_width, info.sensor_height) == (800, 800)
        assert info.pixel_formats == ("Mono8",)
        assert info.vendor == "Machine Vision Games Ltd."


def test_selection_precedence_is_serial_then_id_then_index():
    # viky's serials equal its indices, so precedence is shown on a listing where they differ.
    listing = [GenicamDevice(0, "1", "cam-a", "", "", ""), GenicamDevice(1, "7", "1", "", "", ""),
               GenicamDevice(2, "9", "cam-c", "", "", "")]
    assert _select(listing, "1", "x.cti").index == 0       # serial "1" beats id "1" and index 1
    assert _select(listing, "cam-c", "x.cti").index == 2   # id
    assert _select(listing, "2", "x.cti").index == 2       # index
    with pytest.raises(DeviceError, match="several devices by serial"):
        _select(listing + [GenicamDevice(3, "7", "d", "", "", "")], "7", "x.cti")


def test_open_by_index_on_viky():
    with GenicamCamera(CTI, device="2") as cam:
        assert cam.info().device_id == "VikyTL_DEV_blue"


def test_unknown_device_names_what_is_there():
    cam = GenicamCamera(CTI, device="no-such-camera")
    with pytest.raises(DeviceError, match=r"no device 'no-such-camera'.*VikyTL_DEV_red.*VikyTL_DEV_blue"):
        cam.open()
    with pytest.raises(DeviceError, match="no device '3'"):
        GenicamCamera(CTI, device="3").open()
    assert harvester_for(CTI) is None  # a failed open leaves nothing held


def test_bad_constructor_arguments(tmp_path):
    with pytest.raises(ValueError, match="cti: no such file"):
        GenicamCamera(str(tmp_path / "missing.cti"))
    with pytest.raises(ValueError, match="device:"):
        GenicamCamera(CTI, device="")
    with pytest.raises(ValueError, match="timeout_s"):
        GenicamCamera(CTI, timeout_s=0)
    bogus = tmp_path / "bogus.cti"
    bogus.write_text("not a GenTL producer")
    with pytest.raises(DeviceError, match="lists no devices"):
        GenicamCamera(str(bogus)).open()


def test_open_keeps_ctrl_c_a_keyboard_interrupt():
    before = signal.getsignal(signal.SIGINT)
    with GenicamCamera(CTI):
        assert signal.getsignal(signal.SIGINT) is before


# -- settings ------------------------------------------------------------------------------------------------
def test_open_puts_the_camera_in_mono8_free_running(camera):
    settings = camera.settings()
    assert settings.pixel_format == "Mono8"  # viky starts in RGBa8
    assert settings.trigger == "free"
    assert math.isnan(settings.exposure_us) and math.isnan(settings.gain_db)


def test_open_leaves_a_colour_format_for_mono8_and_a_colour_buffer_is_refused(camera):
    assert camera.set_feature("PixelFormat", "RGBa8") == "RGBa8"
    assert camera.settings().pixel_format == "RGBa8"
    with pytest.raises(ProtocolError, match="buffer has pixel format 'RGBa8'"):
        camera.grab(1)
    camera.configure(pixel_format="Mono8")
    assert camera.grab(1)[0].image.dtype == np.uint8  # the refused buffer went back to the queue
    camera.set_feature("PixelFormat", "RGBa8")
    camera.close()
    camera.open()
    assert camera.settings().pixel_format == "Mono8"


def test_roi_gives_frames_of_that_shape(camera):
    applied = camera.configure(roi=Roi(0, 0, 320, 240), pixel_format="Mono8")
    assert applied.roi == Roi(0, 0, 320, 240)
    frames = camera.grab(3)
    assert len(frames) == 3
    for frame in frames:
        assert frame.image.shape == (240, 320)
        assert frame.image.dtype == np.uint8
        assert frame.pixel_format == "Mono8"
    assert frames[0].image.max() > frames[0].image.min()  # a picture, not an empty buffer


def test_roi_change_while_acquiring_restarts(camera):
    camera.configure(roi=Roi(0, 0, 200, 100))
    camera.start()
    camera.configure(roi=Roi(0, 0, 640, 480))
    assert camera.is_acquiring()
    assert camera.grab(1)[0].image.shape == (480, 640)


@pytest.mark.parametrize("roi, message", [
    (Roi(0, 0, 99, 240), r"roi\.width: 99 is outside the allowed range 100\.\.800"),
    (Roi(0, 0, 320, 801), r"roi\.height: 801 is outside the allowed range 100\.\.800"),
])
def test_out_of_range_roi_names_field_and_range(camera, roi, message):
    with pytest.raises(ValueError, match=message):
        camera.configure(roi=roi)


def test_pixel_format_not_offered_lists_the_offered_ones(camera):
    with pytest.raises(ValueError, match=r"pixel_format: 'Mono12' is not offered by this camera; it offers Mono8$"):
        camera.configure(pixel_format="Mono12")


@pytest.mark.parametrize("change, node", [
    ({"exposure_us": 1000.0}, "ExposureTime"),
    ({"gain_db": 3.0}, "Gain"),
    ({"trigger": "software"}, "TriggerMode"),
    ({"roi": Roi(16, 0, 320, 240)}, "OffsetX"),
])
def test_missing_feature_is_a_typed_error_naming_the_node(camera, change, node):
    with pytest.raises(FeatureNotSupported) as err:
        camera.configure(**change)
    assert err.value.command == node
    assert node in str(err.value)


def test_rejected_configure_changes_nothing(camera):
    camera.configure(roi=Roi(0, 0, 300, 200))
    with pytest.raises(FeatureNotSupported):
        camera.configure(roi=Roi(0, 0, 500, 500), exposure_us=100.0)
    assert camera.settings().roi == Roi(0, 0, 300, 200)


def test_bad_values_are_value_errors(camera):
    with pytest.raises(ValueError, match="trigger: expected 'free' or 'software'"):
        camera.configure(trigger="hardware")
    with pytest.raises(ValueError, match="roi: expected a Roi"):
        camera.configure(roi=(0, 0, 320, 240))


def test_generic_features(camera):
    assert camera.set_feature("AcquisitionFrameRate", 50.0) == 50.0
    assert camera.feature("AcquisitionFrameRate") == 50.0
    with pytest.raises(ValueError, match=r"AcquisitionFrameRate: 500\.0 is outside the allowed range 1\.0\.\.200\.0"):
        camera.set_feature("AcquisitionFrameRate", 500.0)
    with pytest.raises(ValueError, match=r"BouncingBallSize: 2\.5 is not 1 plus a whole multiple of 1"):
        camera.set_feature("BouncingBallSize", 2.5)
    with pytest.raises(ValueError, match="'Auto' is not offered by GenDCStreamingMode; it offers Off, On"):
        camera.set_feature("GenDCStreamingMode", "Auto")
    with pytest.raises(ValueError, match="ChunkModeActive takes True or False"):
        camera.set_feature("ChunkModeActive", 1)
    with pytest.raises(FeatureNotSupported, match="no ExposureTime"):
        camera.feature("ExposureTime")
    with pytest.raises(FeatureNotSupported, match="AcquisitionMode is not writable"):
        camera.set_feature("AcquisitionMode", "SingleFrame")


# -- acquisition ---------------------------------------------------------------------------------------------
def test_frames_are_copies_with_increasing_ids_and_metadata(camera):
    camera.configure(roi=Roi(0, 0, 160, 120))
    first = camera.grab(4)  # more frames than viky's 3 buffers: a view on a requeued buffer would alias
    second = camera.grab(2)
    frames = first + second
    ids = [f.frame_id for f in frames]
    assert ids == sorted(ids) and len(set(ids)) == len(ids) and ids[0] >= 1
    for a in range(len(frames)):
        assert frames[a].image.flags.writeable
        for b in range(a + 1, len(frames)):
            assert not np.shares_memory(frames[a].image, frames[b].image)
    assert not np.array_equal(first[0].image, first[-1].image)  # the ball moved: these are different frames
    meta = frames[0].metadata()
    assert meta["camera_serial"] == "0" and (meta["height"], meta["width"]) == (120, 160)
    assert meta["timestamp_ns"] == -1  # viky reports no buffer timestamps
    assert math.isnan(meta["exposure_us"])  # viky has no ExposureTime to read back
    host_times = [f.host_time_s for f in frames]
    assert host_times == sorted(host_times)


def test_free_running_grab_returns_fresh_frames(camera):
    camera.set_feature("AcquisitionFrameRate", 20.0)
    camera.start()
    time.sleep(0.4)  # ~8 frame periods: frames 1..3 now wait in viky's 3 buffers, shot 0.25 s ago
    frame = camera.grab(1)[0]
    assert frame.frame_id > 3


def test_grab_count_and_bad_arguments(camera):
    assert len(camera.grab(7)) == 7
    with pytest.raises(ValueError, match="n: expected a whole number of frames >= 1, got 0"):
        camera.grab(0)
    with pytest.raises(ValueError, match="timeout_s: must be > 0"):
        camera.grab(1, timeout_s=-1)


def test_frame_that_does_not_come_is_a_timeout_naming_the_count(camera):
    camera.set_feature("AcquisitionFrameRate", 1.0)
    started = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"0 of 3 frames arrived; frame 1 did not come within 0\.3 s"):
        camera.grab(3, timeout_s=0.3)
    assert time.monotonic() - started < 3.0
    camera.set_feature("AcquisitionFrameRate", FAST_HZ)
    assert len(camera.grab(2)) == 2  # still usable


def test_stop_from_another_thread_aborts_a_grab(camera):
    # A frame every second, the stop half-way between the first and the second: the stop may come up to 1.5 s
    # late on a loaded machine before the grab would complete instead of being aborted.
    camera.set_feature("AcquisitionFrameRate", 1.0)
    camera.start()
    stopper = threading.Timer(1.5, camera.stop)
    stopper.start()
    started = time.monotonic()
    with pytest.raises(DeviceError, match=r"aborted by stop\(\) after (\d) of 3 frames") as err:
        camera.grab(3, timeout_s=10.0)
    stopper.join()
    assert time.monotonic() - started < 6.0  # not the 10 s timeout
    arrived = int(re.search(r"after (\d) of", str(err.value)).group(1))
    assert 1 <= arrived <= 2
    assert not camera.is_acquiring()
    camera.set_feature("AcquisitionFrameRate", FAST_HZ)
    assert len(camera.grab(1)) == 1


# -- lifecycle and faults --------------------------------------------------------------------------------------
def test_close_reopen_and_calls_when_closed():
    cam = GenicamCamera(CTI, device="1")
    with pytest.raises(NotConnected, match="not open"):
        cam.grab(1)
    for _ in range(3):
        cam.open()
        cam.open()  # idempotent
        cam.set_feature("AcquisitionFrameRate", FAST_HZ)
        assert len(cam.grab(2)) == 2
        cam.close()
        cam.close()  # idempotent
        assert harvester_for(CTI) is None
    with pytest.raises(NotConnected):
        cam.settings()


def test_one_device_cannot_be_opened_twice_but_two_devices_can():
    with GenicamCamera(CTI, device="0") as first, GenicamCamera(CTI, device="1") as second:
        with pytest.raises(DeviceError, match="in use"):
            GenicamCamera(CTI, device="VikyTL_DEV_red").open()
        for cam, shape in ((first, (100, 200)), (second, (300, 150))):
            cam.set_feature("AcquisitionFrameRate", FAST_HZ)
            cam.configure(roi=Roi(0, 0, shape[1], shape[0]))
        assert first.grab(1)[0].image.shape == (100, 200)
        assert second.grab(1)[0].image.shape == (300, 150)
        assert first.info().device_id == "VikyTL_DEV_red" and second.info().device_id == "VikyTL_DEV_green"


def test_lost_device_raises_connection_lost_and_open_reconnects(camera):
    camera.configure(roi=Roi(0, 0, 256, 128))
    camera.grab(1)
    # Removal as the camera sees it: its image acquirer dies underneath it (what harvesters does to acquirers
    # when the producer goes away). A real cable pull instead surfaces as failing node reads / GenTL errors.
    for ia in harvester_for(CTI).image_acquirers:
        ia.destroy()
    with pytest.raises(ConnectionLost, match=r"serial '0'.*is gone; reconnect\(\) or open\(\) connects it again") as err:
        camera.grab(1)
    assert err.value.command == "grab"
    with pytest.raises(ConnectionLost):
        camera.settings()
    assert not camera.is_acquiring()
    lost = camera.connection()
    assert not lost.connected and lost.lost_since <= time.time() and lost.attempts == 0
    camera.reconnect(wait_for_backoff=True)  # the first attempt is due at once
    assert camera.connection() == LinkState(connected=True)
    assert camera.settings().roi == Roi(0, 0, 256, 128)  # settings in force before the loss come back
    camera.set_feature("AcquisitionFrameRate", FAST_HZ)
    assert camera.grab(2)[1].image.shape == (128, 256)


def test_reconnect_needs_an_opened_camera_and_does_nothing_while_connected(camera):
    never = GenicamCamera(CTI, device="1")
    assert never.connection() == LinkState(connected=False, error="not open")
    with pytest.raises(NotConnected, match=r"^camera: camera is not open; call open\(\) \(command 'reconnect'\)$"):
        never.reconnect()
    frame_id = camera.grab(1)[0].frame_id
    camera.reconnect()
    assert camera.grab(1)[0].frame_id > frame_id  # the same acquisition: nothing was reopened


def test_a_failed_first_open_is_not_an_outage(tmp_path):
    with GenicamCamera(CTI, device="0"):
        second = GenicamCamera(CTI, device="0")
        with pytest.raises(DeviceError, match="in use"):
            second.open()
        assert second.connection() == LinkState(connected=False, error="not open")


def test_producer_reset_underneath_is_a_lost_device_and_recoverable(camera):
    camera.grab(1)
    harvester_for(CTI).reset()  # the whole producer goes away: every device with it
    with pytest.raises(ConnectionLost):
        camera.start()
    camera.open()
    camera.set_feature("AcquisitionFrameRate", FAST_HZ)
    assert len(camera.grab(3)) == 3


# -- buffer conversion -----------------------------------------------------------------------------------------
def test_deep_formats_become_uint16_unscaled():
    raw = np.arange(12, dtype=np.uint16) * 300  # Mono12 values up to 3300
    image = _copy_image(raw, 4, 3, "Mono12")
    assert image.dtype == np.uint16 and image.shape == (3, 4)
    assert image[2, 3] == 3300
    raw[0] = 1
    assert image[0, 0] == 0  # a copy, not a view on the buffer


@pytest.mark.parametrize("data, fmt, message", [
    (np.zeros(12, np.uint8), "RGBa8", "pixel format 'RGBa8'"),
    (np.zeros(11, np.uint8), "Mono8", "11 uint8 values for 4x3"),
    (np.zeros(12, np.uint8), "Mono16", "12 uint8 values for 4x3"),
])
def test_unusable_buffers_are_protocol_errors(data, fmt, message):
    with pytest.raises(ProtocolError, match=message):
        _copy_image(data, 4, 3, fmt)
