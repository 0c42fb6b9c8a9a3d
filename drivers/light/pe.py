"""Serial driver of the LED controller: the pE-300 style protocol of ``shared/spec/led-pe.md``.

Commands end with CR and get exactly one answer line; ``ERR:<reason>`` becomes a
:class:`~drivers.errors.ControllerError` naming the command. Channel switching goes through the controller's
selection (``CSN``/``CSF`` act on the selected channels), so :meth:`PeLight.set_on` leaves exactly the channel it
switched selected. After a lost link, :meth:`PeLight.reconnect` connects again (see :mod:`drivers.serial_link`)
and re-reads the model and channels; a controller that was restarted has every LED off.
"""

from __future__ import annotations

import re

from drivers.errors import ControllerError, NotConnected, ProtocolError
from drivers.light.base import ChannelState, Light
from drivers.light.checks import check_channel, check_intensity
from drivers.serial_link import SerialLink

DEVICE = "light"
_CSS = re.compile(r"CSS((?:[A-Z][SX][NF]\d{3})+)")
_CHANNEL = re.compile(r"C([A-Z])(\d{3})([NF])")
_LAMS = re.compile(r"LAMS:([A-Z]=\d+(?:,[A-Z]=\d+)*)")


class PeLight(Light):
    """A pE-style LED controller over any pyserial URL.

    Parameters
    ----------
    port
        ``/dev/ttyUSB1``, a pty path, ``socket://host:port``, ...
    baudrate
        Line speed.
    timeout_s
        Longest wait for one answer.
    """

    def __init__(self, port: str, *, baudrate: int = 57600, timeout_s: float = 1.0) -> None:
        self._link = SerialLink(port, baudrate=baudrate, timeout_s=timeout_s, device=DEVICE,
                                handshake=self._handshake)
        self._channels: tuple[str, ...] | None = None

    def open(self) -> None:
        """Connect, check it is a pE controller and learn its channels; stays closed if it does not answer."""
        self._link.open()

    def _handshake(self) -> None:
        model = self.request("XMODEL")
        if not model.startswith("XMODEL:"):
            raise ProtocolError(f"not a pE controller: {model!r}", device=DEVICE, command="XMODEL")
        self._channels = tuple(self._status("CSS?"))

    def close(self) -> None:
        self._link.close()
        self._channels = None

    # -- protocol --------------------------------------------------------------------------------------------
    def request(self, command: str) -> str:
        """Send one command; return its answer line (without CR/LF). ``ERR:`` answers raise ControllerError."""
        with self._link.lock:
            self._link.send(command.encode("ascii") + b"\r", command=command)
            raw = self._link.read_line(self._link.deadline(), command=command)
        try:
            answer = raw.decode("ascii").rstrip("\r\n")
        except UnicodeDecodeError:
            raise ProtocolError(f"answer is not ASCII: {raw!r}", device=DEVICE, command=command) from None
        if answer.startswith("ERR:"):
            raise ControllerError(answer[4:] or "refused", device=DEVICE, command=command)
        return answer

    def _status(self, command: str) -> dict[str, tuple[bool, bool, int]]:
        """Send a command answered by the global status; return channel -> (selected, on, intensity)."""
        answer = self.request(command)
        match = _CSS.fullmatch(answer)
        if not match:
            raise ProtocolError(f"expected a CSS status line, got {answer!r}", device=DEVICE, command=command)
        body = match[1]
        return {body[i]: (body[i + 1] == "S", body[i + 2] == "N", int(body[i + 3:i + 6]))
                for i in range(0, len(body), 6)}

    def _check_channel(self, channel: str) -> str:
        return check_channel(channel, self.channels())

    # -- Light API -------------------------------------------------------------------------------------------
    def identify(self) -> str:
        model = self.request("XMODEL").removeprefix("XMODEL:")
        version = self.request("XVER").removeprefix("XVER:")
        return f"{model}, firmware {version}"

    def channels(self) -> tuple[str, ...]:
        if self._channels is None:
            raise NotConnected("not open: the channels are read at open()", device=DEVICE, command="CSS?")
        return self._channels

    def wavelengths_nm(self) -> dict[str, int]:
        """``LAMS``: the LED wavelength of each channel."""
        answer = self.request("LAMS")
        match = _LAMS.fullmatch(answer)
        if not match:
            raise ProtocolError(f"expected LAMS:A=<nm>,..., got {answer!r}", device=DEVICE, command="LAMS")
        return {item[0]: int(item[2:]) for item in match[1].split(",")}

    def set_intensity(self, channel: str, intensity_pct: float) -> None:
        self._check_channel(channel)
        level = check_intensity(intensity_pct)
        command = f"C{channel}I{level:03d}"
        if self._status(command)[channel][2] != level:
            raise ProtocolError(f"controller did not take intensity {level}", device=DEVICE, command=command)

    def set_on(self, channel: str, on: bool) -> None:
        self._switch([self._check_channel(channel)], on)

    def off(self) -> None:
        """All channels off with one ``CSF`` (after selecting them all)."""
        self._switch(list(self.channels()), False)

    def _switch(self, wanted: list[str], on: bool) -> None:
        # One lock for the whole sequence: the selection is shared state on the controller.
        with self._link.lock:
            status = self._status("CSS?")
            for name, (selected, _, _) in status.items():
                if selected != (name in wanted):
                    status = self._status(f"C{name}{'S' if name in wanted else 'X'}")
            command = "CSN" if on else "CSF"
            status = self._status(command)
        if any(status[name][1] != on for name in wanted):
            raise ProtocolError(f"channels {wanted} did not switch {'on' if on else 'off'}", device=DEVICE,
                                command=command)

    def state(self) -> dict[str, ChannelState]:
        return {name: ChannelState(on=on, intensity_pct=float(level))
                for name, (_, on, level) in self._status("CSS?").items()}

    def channel_state(self, channel: str) -> ChannelState:
        """``C<ch>?``: one channel's intensity and on/off."""
        command = f"C{self._check_channel(channel)}?"
        answer = self.request(command)
        match = _CHANNEL.fullmatch(answer)
        if not match or match[1] != channel:
            raise ProtocolError(f"expected C{channel}<nnn><N|F>, got {answer!r}", device=DEVICE, command=command)
        return ChannelState(on=match[3] == "N", intensity_pct=float(match[2]))

    def set_pod_enabled(self, enabled: bool) -> None:
        """``PORT:P=ON`` / ``PORT:P=OFF``: enable or lock the front pod (manual control)."""
        command = f"PORT:P={'ON' if enabled else 'OFF'}"
        answer = self.request(command)
        if answer != command:
            raise ProtocolError(f"expected {command!r}, got {answer!r}", device=DEVICE, command=command)
