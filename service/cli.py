"""The ``omm3d`` command: run the service, commission the devices, serve the device emulators.

``omm3d devices`` is for the engineer who installs a head: each subcommand opens only the device it needs, does
one thing, prints the result, and exits non-zero with a one-line reason when a device does not answer.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable

from drivers.config import ConfigError, load_config
from drivers.errors import DeviceError
from drivers.instrument import Instrument


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help()
        return 2
    try:
        return args.run(args) or 0
    except (ConfigError, DeviceError, ValueError) as exc:
        print(f"omm3d: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="omm3d", description="omm3d: on-machine optical 3D surface metrology")
    commands = parser.add_subparsers(title="commands")

    serve = commands.add_parser("serve", help="run the measurement service (HTTP API and dashboard)")
    _config_option(serve)
    serve.add_argument("--host", default=os.environ.get("OMM3D_HOST", "127.0.0.1"))
    serve.add_argument("--port", type=int, default=int(os.environ.get("OMM3D_PORT", "8000")))
    serve.add_argument("--data-dir", default=os.environ.get("OMM3D_DATA_DIR", "data"),
                       help="where job records and raw data are kept (default: ./data)")
    serve.set_defaults(run=_serve)

    devices = commands.add_parser("devices", help="commission the camera, stage and light one command at a time")
    _config_option(devices)
    dev = devices.add_subparsers(title="device commands")
    dev.add_parser("status", help="identify every device and print its state").set_defaults(run=_status)
    stage = dev.add_parser("stage", help="Z-stage").add_subparsers(title="stage commands")
    stage.add_parser("home", help="servo on and reference move").set_defaults(run=_stage_home)
    move = stage.add_parser("move", help="absolute move, wait until settled")
    move.add_argument("z_um", type=float, help="target in micrometres")
    move.set_defaults(run=_stage_move)
    stage.add_parser("position", help="print the measured position in µm").set_defaults(run=_stage_position)
    light = dev.add_parser("light", help="LED channels: `light CH PCT` or `light off`")
    light.add_argument("channel", help="channel letter (A, B, C) or 'off' for all channels off")
    light.add_argument("intensity_pct", type=float, nargs="?", help="0..100; 0 switches the channel off")
    light.set_defaults(run=_light)
    grab = dev.add_parser("grab", help="grab N frames into DIR as TIFF plus frames.json")
    grab.add_argument("n", type=int)
    grab.add_argument("--out", required=True, type=Path)
    grab.set_defaults(run=_grab)

    emulate = commands.add_parser("emulate", help="serve a device emulator on a pseudo-terminal or TCP port")
    emulate.add_argument("device", choices=["stage", "light"])
    where = emulate.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="create a pseudo-terminal and print its path")
    where.add_argument("--tcp", type=int, metavar="PORT", help="listen on 127.0.0.1:PORT")
    emulate.set_defaults(run=_emulate)
    return parser


def _config_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=os.environ.get("OMM3D_CONFIG"),
                        help="instrument TOML file (default: the built-in simulated instrument)")


def _instrument(args: argparse.Namespace) -> Instrument:
    return Instrument.from_config(load_config(args.config))


def _with_device(args: argparse.Namespace, name: str, action: Callable[[Instrument], None]) -> int:
    """Open just the device a command needs, so a dead camera does not block homing the stage.

    A simulated camera renders what the stage and light do, so it needs them open too.
    """
    instrument = _instrument(args)
    names = ["stage", "light", "camera"] if name == "camera" and instrument.simulator is not None else [name]
    opened = []
    try:
        for device_name in names:
            getattr(instrument, device_name).open()
            opened.append(getattr(instrument, device_name))
        action(instrument)
    finally:
        for device in reversed(opened):
            device.close()
    return 0


def _serve(args: argparse.Namespace) -> int:
    from service.server import serve

    serve(args.config, host=args.host, port=args.port, data_dir=args.data_dir)
    return 0


def _status(args: argparse.Namespace) -> int:
    instrument = _instrument(args)
    open_errors: dict[str, str] = {}
    for name in ("stage", "light", "camera"):
        try:
            getattr(instrument, name).open()
        except DeviceError as exc:
            open_errors[name] = str(exc)
    try:
        status = instrument.status()
        identity = {name: getattr(instrument, name).identify()
                    for name in ("stage", "light") if status.health[name].ok}
        print(_dumps({"identity": identity, **status.as_dict()}, indent=2, default=str))
    finally:
        for name in ("camera", "light", "stage"):
            try:
                getattr(instrument, name).close()
            except DeviceError:
                pass
    failures = [f"{name}: {open_errors.get(name) or health.message}"
                for name, health in status.health.items() if not health.ok]
    if failures:
        print("omm3d: " + "; ".join(failures), file=sys.stderr)
        return 1
    return 0


def _stage_home(args: argparse.Namespace) -> int:
    def home(instrument: Instrument) -> None:
        instrument.stage.home(timeout_s=instrument.config.stage.home_timeout_s)
        print(f"referenced; z_um={instrument.stage.position_um():.3f}")

    return _with_device(args, "stage", home)


def _stage_move(args: argparse.Namespace) -> int:
    def move(instrument: Instrument) -> None:
        stage = instrument.stage
        if not stage.is_referenced():
            raise DeviceError("not referenced: run `omm3d devices stage home` first", device="stage")
        low, high = stage.travel_um()
        distance_um = abs(args.z_um - stage.position_um())
        timeout_s = instrument.config.stage.timeout_s + 2.0 * distance_um / stage.velocity_um_s()
        stage.move_and_wait(args.z_um, timeout_s=timeout_s)
        print(f"z_um={stage.position_um():.3f} (travel {low:.1f}..{high:.1f} µm)")

    return _with_device(args, "stage", move)


def _stage_position(args: argparse.Namespace) -> int:
    return _with_device(args, "stage", lambda instrument: print(f"z_um={instrument.stage.position_um():.3f}"))


def _light(args: argparse.Namespace) -> int:
    def switch(instrument: Instrument) -> None:
        light = instrument.light
        if args.channel.lower() == "off":
            if args.intensity_pct is not None:
                raise ValueError("light off: takes no intensity")
            light.off()
        else:
            if args.intensity_pct is None:
                raise ValueError(f"light {args.channel}: give an intensity in percent (0..100)")
            levels = {ch: st.intensity_pct for ch, st in light.state().items() if st.on}
            levels[args.channel] = args.intensity_pct
            light.apply(levels)
        print(_dumps({ch: {"on": st.on, "intensity_pct": st.intensity_pct} for ch, st in light.state().items()}))

    return _with_device(args, "light", switch)


def _grab(args: argparse.Namespace) -> int:
    import tifffile

    if args.n < 1:
        raise ValueError(f"grab: N must be at least 1, got {args.n}")

    def grab(instrument: Instrument) -> None:
        camera = instrument.camera
        instrument.apply_camera_config()
        frames = camera.grab(args.n, timeout_s=instrument.config.camera.timeout_s)
        args.out.mkdir(parents=True, exist_ok=True)
        records = []
        for index, frame in enumerate(frames):
            name = f"frame_{index:04d}.tiff"
            _write_atomically(args.out / name, lambda path, image=frame.image: tifffile.imwrite(path, image))
            records.append({"file": name, **frame.metadata()})
        text = _dumps({"camera": _camera_identity(camera), "frames": records}, indent=2, default=str)
        _write_atomically(args.out / "frames.json", lambda path: Path(path).write_text(text, encoding="utf-8"))
        print(f"{len(frames)} frame(s) written to {args.out}")

    return _with_device(args, "camera", grab)


def _dumps(value: object, **options: object) -> str:
    """JSON with NaN (a reading the device could not give, e.g. exposure on a camera without ExposureTime) as null."""
    def clean(item: object) -> object:
        if isinstance(item, float) and math.isnan(item):
            return None
        if isinstance(item, dict):
            return {key: clean(val) for key, val in item.items()}
        if isinstance(item, (list, tuple)):
            return [clean(val) for val in item]
        return item

    return json.dumps(clean(value), allow_nan=False, **options)


def _camera_identity(camera) -> dict:
    info = camera.info()
    return {"vendor": info.vendor, "model": info.model, "serial": info.serial, "device_id": info.device_id}


def _write_atomically(path: Path, write: Callable[[str], None]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _emulate(args: argparse.Namespace) -> int:
    from drivers.emulation import serve

    serve(args.device, pty=args.pty, tcp_port=args.tcp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
