"""Instrument configuration: the documented keys load, defaults describe the simulated head, mistakes name the key."""

import textwrap

import pytest

from drivers.config import ConfigError, InstrumentConfig, load_config


def write(tmp_path, text):
    path = tmp_path / "head.toml"
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def test_no_file_is_the_simulated_instrument():
    config = load_config(None)
    assert (config.camera.backend, config.stage.backend, config.light.backend) == ("simulated",) * 3
    assert config.optics.px_um == pytest.approx(3.45 / 5.0)


def test_the_integrators_keys_load(tmp_path):
    path = write(tmp_path, """
        [camera]
        backend = "genicam"
        cti = "/opt/vendor/lib/producer.cti"
        device = "0"
        [stage]
        backend = "gcs"
        port = "/dev/ttyUSB0"
        baudrate = 115200
        [light]
        backend = "pe"
        port = "/dev/ttyUSB1"
        baudrate = 57600
    """)
    config = load_config(path)
    assert config.camera.cti == "/opt/vendor/lib/producer.cti"
    assert config.camera.device == "0"
    assert (config.stage.port, config.stage.baudrate) == ("/dev/ttyUSB0", 115200)
    assert (config.light.port, config.light.baudrate) == ("/dev/ttyUSB1", 57600)


def test_pyserial_urls_are_ports(tmp_path):
    path = write(tmp_path, """
        [stage]
        backend = "gcs"
        port = "socket://127.0.0.1:50000"
    """)
    assert load_config(path).stage.port == "socket://127.0.0.1:50000"


@pytest.mark.parametrize(
    "text, message",
    [
        ("[stage]\nbaudrat = 9600\n", "stage.baudrat: Extra inputs are not permitted"),
        ("[stage]\nbackend = \"gcs\"\n", "stage.port: the gcs backend needs a serial port"),
        ("[light]\nbackend = \"pe\"\n", "light.port: the pe backend needs a serial port"),
        ("[camera]\nbackend = \"genicam\"\n", "camera.cti: the genicam backend needs the path of a GenTL producer"),
        ("[camera]\nbackend = \"usb\"\n", "camera.backend: Input should be 'genicam' or 'simulated'"),
        ("[camera]\nexposure_us = -5\n", "camera.exposure_us: Input should be greater than 0"),
        ("[stage]\nmin_um = 10\nmax_um = 5\n", "stage.min_um (10.0) must be below stage.max_um (5.0)"),
        ("[stage\n", "not valid TOML"),
    ],
)
def test_mistakes_name_the_key(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "absent.toml")


def test_defaults_round_trip_through_toml_types():
    # The model must accept its own dump, so a stored configuration (recorded with measurements) reloads.
    config = InstrumentConfig()
    assert InstrumentConfig.model_validate(config.model_dump()) == config
