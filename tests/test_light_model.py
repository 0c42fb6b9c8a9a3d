"""The LED model and the simulated light: selection semantics, intensity, rise time, illumination."""

from __future__ import annotations

import math

import pytest

from drivers.errors import NotConnected
from drivers.light.base import ChannelState
from drivers.light.model import LightFault, LightModel, LightParams
from drivers.light.simulated import SimulatedLight


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


def test_only_selected_channels_react_to_switching():
    model = LightModel(clock=Clock())
    model.set_intensity("A", 40)
    model.set_intensity("B", 70)
    model.select("A", True)
    model.switch_selected(True)
    status = model.status()
    assert status["A"].on and not status["B"].on
    model.select("A", False)  # deselecting leaves the channel as it is ...
    model.switch_selected(False)  # ... and out of CSF's reach
    assert model.status()["A"].on
    with pytest.raises(LightFault, match="outside 0..100"):
        model.set_intensity("A", 101)
    with pytest.raises(LightFault, match="unknown channel 'D'"):
        model.select("D", True)


def test_led_rises_and_falls_with_its_time_constant():
    clock = Clock()
    model = LightModel(LightParams(rise_time_s=0.002), clock=clock)
    model.set_intensity("A", 80)
    model.select("A", True)
    model.switch_selected(True)
    assert model.output("A") == 0.0
    clock.t += 0.002
    assert model.output("A") == pytest.approx(0.8 * (1 - math.exp(-1)))
    clock.t += 0.05
    assert model.output("A") == pytest.approx(0.8, rel=1e-9)
    model.set_intensity("A", 20)  # continues from where it is
    clock.t += 0.002
    assert model.output("A") == pytest.approx(0.2 + 0.6 * math.exp(-1))
    model.switch_selected(False)
    clock.t += 0.05
    assert model.output("A") == pytest.approx(0.0, abs=1e-9)


def test_illumination_sums_lit_channels_with_their_scales():
    clock = Clock()
    model = LightModel(LightParams(scales=(1.0, 0.5, 2.0)), clock=clock)
    for name, level in (("A", 50), ("B", 100), ("C", 10)):
        model.set_intensity(name, level)
        model.select(name, True)
    model.select("C", False)
    model.switch_selected(True)
    clock.t += 1.0
    assert model.illumination() == pytest.approx(0.5 * 1.0 + 1.0 * 0.5)


def test_simulated_light_api_and_rise():
    clock = Clock()
    light = SimulatedLight(params=LightParams(rise_time_s=0.003), clock=clock)
    light.open()
    assert light.channels() == ("A", "B", "C")
    light.apply({"A": 50.4, "C": 25})
    assert light.state() == {"A": ChannelState(True, 50.0), "B": ChannelState(False, 0.0),
                             "C": ChannelState(True, 25.0)}
    assert light.illumination() == 0.0  # nothing yet: the LEDs have just been switched
    clock.t += 0.003
    assert light.illumination() == pytest.approx(0.75 * (1 - math.exp(-1)))
    clock.t += 0.1
    assert light.illumination() == pytest.approx(0.75)
    light.set_on("C", False)
    clock.t += 0.1
    assert light.illumination() == pytest.approx(0.5)
    light.off()
    assert not any(st.on for st in light.state().values())


def test_simulated_light_bad_input_and_closed():
    light = SimulatedLight()
    light.open()
    with pytest.raises(ValueError, match=r"intensity_pct must be a number in 0..100, got 101"):
        light.set_intensity("A", 101)
    with pytest.raises(ValueError, match=r"unknown channel 'D'; this controller has \['A', 'B', 'C'\]"):
        light.set_on("D", True)
    with pytest.raises(ValueError, match="unknown channel"):
        light.apply({"Z": 10})
    light.close()
    with pytest.raises(NotConnected):
        light.state()
