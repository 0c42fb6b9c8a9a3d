"""Serving a device emulator on a pseudo-terminal or on TCP, with faults to inject.

A driver under test opens the emulator exactly as it opens hardware: the pty's path (a real tty, opened by pyserial
like ``/dev/ttyUSB0``) or ``socket://127.0.0.1:PORT``. The pty is reached through a stable symbolic link, like the
``/dev/serial/by-id`` links udev makes, so that a "dropped connection" (the pty is hung up and a new one made, as
when a USB adapter is pulled and plugged back in) leaves the driver's configured port valid for ``close(); open()``.

The emulated controller outlives its connections: a reconnecting driver finds it in the state it left it.

``omm3d emulate stage --pty`` / ``--tcp PORT`` and ``omm3d emulate light ...`` call :func:`serve`.
"""

from __future__ import annotations

import abc
import os
import select
import signal
import socket
import sys
import tempfile
import threading
import tty
from dataclasses import dataclass
from typing import Callable, TextIO

# Longest command line an emulator buffers; more without a terminator is noise on the line and is dropped.
_MAX_LINE = 1024
GARBAGE = b"\x8f\xfe?\x00#\xa7"


class LineEmulator(abc.ABC):
    """A controller that reads terminated command lines (and optionally single-byte commands) and answers.

    Subclasses set :attr:`eol` (the command terminator), :attr:`immediate` (single-byte commands executed where
    they appear in the stream, without a terminator) and implement :meth:`command` and :meth:`immediate_command`.
    """

    eol: bytes = b"\n"
    ignored: bytes = b""
    immediate: frozenset[int] = frozenset()

    def feed(self, data: bytes, pending: bytearray) -> list[bytes]:
        """Consume received bytes; return the answers of the commands they complete, in order.

        ``pending`` is the connection's partial line, kept by the caller between calls.
        """
        answers: list[bytes] = []
        for byte in data:
            answer: bytes | None = None
            if byte in self.immediate:
                answer = self.immediate_command(byte)
            elif byte == self.eol[0]:
                line = pending.decode("ascii", errors="replace").strip()
                pending.clear()
                if line:
                    answer = self.command(line)
            elif byte not in self.ignored:
                pending.append(byte)
                if len(pending) > _MAX_LINE:
                    pending.clear()
            if answer is not None:
                answers.append(answer)
        return answers

    @abc.abstractmethod
    def command(self, line: str) -> bytes | None:
        """Execute one command line (terminator stripped); return the complete answer, or ``None``."""

    def immediate_command(self, byte: int) -> bytes | None:
        """Execute a single-byte command."""
        return None


@dataclass
class Faults:
    """Faults a test injects into a running server; changes take effect at the next received command.

    Attributes
    ----------
    mute
        Stop answering: received bytes are swallowed unexecuted, as by a hung controller.
    garbage
        Replace every answer by bytes that are not the protocol (non-ASCII, ending with LF).
    delay_s
        Wait this long before sending each answer.
    drop_next
        Drop the connection when the next command arrives (that command is lost); resets itself, and the server
        accepts the next connection.
    """

    mute: bool = False
    garbage: bool = False
    delay_s: float = 0.0
    drop_next: bool = False

    def clear(self) -> None:
        self.mute = self.garbage = self.drop_next = False
        self.delay_s = 0.0


class _Dropped(Exception):
    pass


class EmulatorServer:
    """Serve one emulator on a pty or on TCP from a background thread.

    Parameters
    ----------
    emulator
        The controller. Several servers may share one (the same controller on two ports).
    pty
        Serve on a new pseudo-terminal; :attr:`url` is a stable link to it.
    tcp_port
        Serve on ``127.0.0.1:tcp_port`` instead (0 picks a free port); :attr:`url` is ``socket://...``.
    host
        Interface to listen on for TCP.
    """

    def __init__(self, emulator: LineEmulator, *, pty: bool = False, tcp_port: int | None = None,
                 host: str = "127.0.0.1") -> None:
        if pty == (tcp_port is not None):
            raise ValueError("EmulatorServer: give exactly one of pty=True or tcp_port")
        if tcp_port is not None and not (isinstance(tcp_port, int) and 0 <= tcp_port <= 65535):
            raise ValueError(f"EmulatorServer: tcp_port must be an integer in 0..65535, got {tcp_port!r}")
        self.emulator = emulator
        self.faults = Faults()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._pending = bytearray()
        self._linkdir: str | None = None
        #: The current pty's own device path (a new one after each drop); ``None`` for TCP.
        self.tty_path: str | None = None
        if pty:
            self._linkdir = tempfile.mkdtemp(prefix="omm3d-emu-")
            self.url = os.path.join(self._linkdir, "tty")
            self._new_pty()
        else:
            self._listener = socket.create_server((host, tcp_port))
            self.url = f"socket://{host}:{self._listener.getsockname()[1]}"

    # -- pty -------------------------------------------------------------------------------------------------
    def _new_pty(self) -> None:
        """Make a pty and point the link at it; the previous pty, if any, is hung up only afterwards, so that a
        driver that sees the hang-up and reopens at once finds the new one."""
        master, slave = os.openpty()
        # Raw: no echo and no LF->CRLF translation before the driver opens it (pyserial sets raw mode too).
        tty.setraw(slave)
        path = os.ttyname(slave)
        tmp = self.url + ".new"
        os.symlink(path, tmp)
        os.replace(tmp, self.url)
        self.tty_path = path
        self._hang_up_pty()
        self._master, self._slave = master, slave
        self._pending.clear()

    def _hang_up_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    # -- lifecycle -------------------------------------------------------------------------------------------
    def start(self) -> "EmulatorServer":
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"emulator {self.url}", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and release the pty or socket. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None
            if self._listener is not None:
                self._listener.close()
                self._listener = None
            self._hang_up_pty()
            if self._linkdir is not None:
                for name in os.listdir(self._linkdir):
                    os.unlink(os.path.join(self._linkdir, name))
                os.rmdir(self._linkdir)
                self._linkdir = None

    def __enter__(self) -> "EmulatorServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- serving ---------------------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                readers = [fd for fd in (self._master, self._listener, self._client) if fd is not None]
            try:
                ready, _, _ = select.select(readers, [], [], 0.05)
            except (OSError, ValueError):
                continue  # a descriptor was closed by stop(); the loop condition ends it
            # Data before connections: a new client replaces the current one, whose last bytes must count first.
            for source in sorted(ready, key=lambda s: s is self._listener):
                if source is self._listener:
                    self._accept()
                else:
                    self._receive(source)

    def _accept(self) -> None:
        conn, _ = self._listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._client is not None:
            # One client at a time, as the controller's TCP port: a new connection replaces a stale one.
            self._client.close()
        self._client = conn
        self._pending.clear()

    def _receive(self, source: int | socket.socket) -> None:
        try:
            data = os.read(source, 4096) if isinstance(source, int) else source.recv(4096)
        except OSError:
            data = b""
        if not data:
            # TCP: the client went away. (A pty master never reads EOF here: this server keeps the slave open.)
            if source is self._client:
                self._client.close()
                self._client = None
            return
        try:
            self._process(data, source)
        except _Dropped:
            self._drop()
        except OSError:
            if source is self._client:
                self._client.close()
                self._client = None

    def _process(self, data: bytes, source: int | socket.socket) -> None:
        faults = self.faults
        if faults.drop_next:
            faults.drop_next = False
            raise _Dropped
        if faults.mute:
            return
        for answer in self.emulator.feed(data, self._pending):
            if faults.delay_s > 0 and self._stop.wait(faults.delay_s):
                return
            if faults.garbage:
                answer = GARBAGE + b"\n"
            if isinstance(source, int):
                os.write(source, answer)
            else:
                source.sendall(answer)

    def _drop(self) -> None:
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None
            if self._linkdir is not None:
                self._new_pty()


def make_emulator(kind: str) -> LineEmulator:
    """A fresh emulated controller: ``"stage"`` (GCS Z-stage) or ``"light"`` (pE LED controller)."""
    if kind == "stage":
        from drivers.stage.emulator import GcsEmulator

        return GcsEmulator()
    if kind == "light":
        from drivers.light.emulator import PeEmulator

        return PeEmulator()
    raise ValueError(f"kind must be 'stage' or 'light', got {kind!r}")


def serve(kind: str, *, pty: bool, tcp_port: int | None, out: TextIO = sys.stdout,
          until: Callable[[], bool] | None = None) -> None:
    """Serve one emulated controller on a pty and/or TCP until interrupted (Ctrl-C).

    Prints one line per port, ``<kind> emulator: <url>``, the URL to put in the configuration's ``port``.

    Parameters
    ----------
    kind
        ``"stage"`` or ``"light"``.
    pty
        Serve on a pseudo-terminal.
    tcp_port
        Serve on TCP ``127.0.0.1:tcp_port`` (0: any free port); ``None``: no TCP.
    out
        Where the URLs are printed.
    until
        Polled every 0.1 s; serving ends when it returns true (for callers that stop it other than by Ctrl-C).
    """
    if not pty and tcp_port is None:
        raise ValueError("serve: choose pty=True and/or a tcp_port")
    emulator = make_emulator(kind)
    servers = []
    if pty:
        servers.append(EmulatorServer(emulator, pty=True))
    if tcp_port is not None:
        servers.append(EmulatorServer(emulator, tcp_port=tcp_port))
    # SIGTERM (how a supervisor or a test ends the process) stops serving like Ctrl-C, so the pty link is removed.
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if in_main else None
    try:
        for server in servers:
            server.start()
            print(f"{kind} emulator: {server.url}", file=out, flush=True)
        idle = threading.Event()
        while not (until is not None and until()):
            idle.wait(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        for server in servers:
            server.stop()
        if in_main:
            signal.signal(signal.SIGTERM, previous)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
