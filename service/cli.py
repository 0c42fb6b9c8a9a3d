"""The ``omm3d`` command: run the service, measure through it, commission the devices, serve the device emulators.

``omm3d devices`` is for the engineer who installs a head: each subcommand opens only the device it needs, does
one thing, prints the result, and exits non-zero with a one-line reason when a device does not answer.

Every failure is one line on stderr, ``omm3d: <what went wrong>``, never a traceback. Exit status (docs/cli.md):
0 done; 1 an error (bad input, a device, the service refused or cannot be reached, the job did not succeed); 2 a
command line argparse rejects (``omm3d run``: also its own meanings, see there); 130 interrupted (Ctrl-C). Ctrl-C
while a job is followed leaves the job running in the service and says how to follow, cancel or download it
(``--cancel-on-interrupt`` cancels it instead).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sqlite3
import sys
import tempfile
from pathlib import Path
from typing import Callable, TextIO

import httpx
import psycopg
import sqlalchemy.exc
from pydantic import TypeAdapter, ValidationError

from drivers.config import ConfigError, load_config, validation_summary
from drivers.errors import DeviceError
from drivers.instrument import Instrument
from api_schemas import Job, JobEvent, JobSpec
from api_schemas.jobs import JOB_KINDS
from service.client import ApiError, Client
from service.connections import DEFAULT_HEADER_TIMEOUT_S, DEFAULT_KEEP_ALIVE_S, DEFAULT_MAX_HEADER_BYTES
from service.diskspace import DEFAULT_MIN_FREE_BYTES
from service.files import atomic_path, write_bytes


EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
"""128 + SIGINT, as a shell reports a command stopped by Ctrl-C."""


class _Parser(argparse.ArgumentParser):
    """argparse without prefix guessing (``--exposure 300`` is an error, not ``--exposure-us``); every subcommand's
    parser is one of these too (``add_subparsers`` makes parsers of the parent's class)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)


class _Interrupted(KeyboardInterrupt):
    """Ctrl-C while a job was followed; what became of the job has been said already."""


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.run(args) or 0
    except KeyboardInterrupt as exc:
        if not isinstance(exc, _Interrupted):
            print("omm3d: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        message = _one_line(exc, getattr(args, "server", None), getattr(args, "data_dir", None))
        if message is None:
            raise
        print(f"omm3d: {message}", file=sys.stderr)
        return EXIT_ERROR


_HTTP_WORDS = {
    400: "the service could not read the request", 401: "the API key was not accepted",
    403: "this API key's role may not do that", 404: "not found", 409: "not possible now",
    413: "too large for the service", 422: "the service refused the request", 429: "too many requests",
    502: "a device failed", 503: "the instrument is not available", 504: "a device did not answer",
}


_STORE_ERRORS = (sqlalchemy.exc.SQLAlchemyError, sqlite3.Error, psycopg.Error)
_FULL_BYTES = 1 << 20
"""Less free than this on the data directory's disk, and a job store error is said to be the full disk's."""


def _one_line(exc: Exception, server: str | None, data_dir: str | None = None) -> str | None:
    """The one line that says what went wrong, in the user's words; ``None`` for a bug (its traceback is wanted)."""
    if isinstance(exc, ApiError):
        words = _HTTP_WORDS.get(exc.status, "the service answered with an error")
        return f"{words}: {exc.detail} (HTTP {exc.status})"
    if isinstance(exc, httpx.ConnectError):
        return f"nothing answers at {server} ({exc}); is the service running (`omm3d serve`), is --server right?"
    if isinstance(exc, httpx.TimeoutException):
        return f"the service at {server} did not answer in time ({exc or type(exc).__name__})"
    if isinstance(exc, (httpx.TransportError, httpx.InvalidURL)):
        return f"--server {server}: {exc}"
    if isinstance(exc, ValidationError):
        return validation_summary(exc)
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror}"
    if isinstance(exc, (ConfigError, DeviceError, ValueError, OSError)):
        return str(exc)
    if isinstance(exc, _STORE_ERRORS):
        # SQLAlchemy wraps the driver's error and appends a link; the driver's first line is what happened.
        detail = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
        full = data_dir is not None and Path(data_dir).exists() and shutil.disk_usage(data_dir).free < _FULL_BYTES
        return f"the job store failed: {detail}" + (f" (the disk of {data_dir} is full)" if full else "")
    return None


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="omm3d", description="omm3d: on-machine optical 3D surface metrology",
                     epilog="Exit status: 0 done, 1 an error (one line on stderr), 2 a bad command line, 130 "
                            "interrupted by Ctrl-C. See docs/cli.md.")
    commands = parser.add_subparsers(title="commands")

    serve = commands.add_parser("serve", help="run the measurement service (HTTP API and dashboard)")
    _config_option(serve)
    serve.add_argument("--host", default=os.environ.get("OMM3D_HOST", "127.0.0.1"))
    serve.add_argument("--port", type=int, default=int(os.environ.get("OMM3D_PORT", "8000")))
    serve.add_argument("--data-dir", default=os.environ.get("OMM3D_DATA_DIR", "data"),
                       help="where job records and raw data are kept (default: ./data)")
    serve.add_argument("--no-startup-key", action="store_true",
                       help="do not print a fresh admin key (for a PC whose log is kept; use `omm3d keys`)")
    limits = serve.add_argument_group("connection limits (issue 18; docs/security.md)")
    limits.add_argument("--max-connections", type=int, default=None, metavar="N",
                        help="open connections at most; beyond it the one waiting longest for its request is closed "
                             "(default: the open-files limit less 192, at most 1024)")
    limits.add_argument("--header-timeout", type=float, default=DEFAULT_HEADER_TIMEOUT_S, metavar="S",
                        help="seconds a connection has to send a request's headers (default: %(default)g)")
    limits.add_argument("--keep-alive", type=float, default=DEFAULT_KEEP_ALIVE_S, metavar="S",
                        help="seconds an idle keep-alive connection is kept (default: %(default)g)")
    limits.add_argument("--max-header-bytes", type=int, default=DEFAULT_MAX_HEADER_BYTES, metavar="B",
                        help="largest request line plus headers, bytes (default: %(default)d)")
    limits.add_argument("--allowed-hosts", default=os.environ.get("OMM3D_ALLOWED_HOSTS"), metavar="H,H",
                        help="Host names the server answers to, comma-separated, '*' for any (default: localhost, "
                             "127.0.0.1, [::1] and --host; for 0.0.0.0 also this PC's name and addresses)")
    serve.add_argument("--min-free-mb", type=float, default=DEFAULT_MIN_FREE_BYTES / (1 << 20), metavar="MB",
                       help="free space (MiB) a job or upload must leave in the data directory, else 507 "
                            "(default: %(default)g)")
    serve.set_defaults(run=_serve)

    keys = commands.add_parser("keys", help="API keys of a data directory (run on the instrument PC)")
    key_commands = keys.add_subparsers(title="key commands")
    create = key_commands.add_parser("create", help="print a new key (shown once)")
    create.add_argument("--role", required=True, choices=["viewer", "operator", "admin"])
    create.add_argument("--label", default="", help="who or what the key is for")
    create.add_argument("--expires-in-days", type=float, default=None, metavar="DAYS",
                        help="the key is refused this many days from now (default: never)")
    create.set_defaults(run=_keys_create)
    listing = key_commands.add_parser("list", help="every key's id, role and label")
    listing.set_defaults(run=_keys_list)
    revoke = key_commands.add_parser("revoke", help="revoke a key by id")
    revoke.add_argument("key_id")
    revoke.set_defaults(run=_keys_revoke)
    retention = commands.add_parser("retention", help="apply the configuration's [retention] policy to a data "
                                                      "directory now (the service does it at start and daily)")
    _config_option(retention)
    retention.add_argument("--dry-run", action="store_true", help="print what would be deleted, delete nothing")
    retention.set_defaults(run=_retention)
    for key_command in (create, listing, revoke, retention):
        key_command.add_argument("--data-dir", default=os.environ.get("OMM3D_DATA_DIR", "data"))

    measure = commands.add_parser(
        "measure", help="run a measurement on a running service: submit, show progress, download the results",
        description="Builds the job spec from KIND and the options (--spec gives any field as JSON), submits it, "
                    "follows its events and downloads every result into --out.")
    measure.add_argument("kind", choices=[kind for kind in JOB_KINDS if kind not in ("process", "program")],
                         help="job kind (programs: `omm3d run`)")
    _job_options(measure)
    measure.add_argument("--exposure-us", type=float, help="camera exposure, µs")
    measure.add_argument("--gain-db", type=float, help="camera gain, dB")
    measure.add_argument("--light", action="append", metavar="CH=PCT", help="e.g. A=40 (repeatable)")
    measure.set_defaults(run=_measure)

    process = commands.add_parser(
        "process", help="upload a stack (multi-page TIFF or .npy) and process it",
        description="Uploads STACK, processes it as a job taken at the heights --z, follows the job and downloads "
                    "every result into --out. A sample to try: docs/samples/step-30um.tiff (--z=-10:40:5 "
                    "--px-um 0.69).")
    process.add_argument("stack", type=Path, help="K x H x W stack")
    process.add_argument("--px-um", type=float, help="lateral pixel size; the instrument's if unset")
    _job_options(process)
    process.set_defaults(run=_process)

    follow = commands.add_parser("follow", help="follow a job until it ends; download its results with --out",
                                 description="Shows the progress of JOB (e.g. after Ctrl-C left it running) until "
                                             "it ends. Exit status 0 if it succeeded, 1 if not.")
    follow.add_argument("job_id", metavar="JOB", help="job id, e.g. j_5d1c0a9e3b21")
    _service_options(follow)
    _follow_options(follow)
    follow.set_defaults(run=_follow)

    cancel = commands.add_parser("cancel", help="cancel a job (a running one stops at its next slice)")
    cancel.add_argument("job_id", metavar="JOB", help="job id")
    _service_options(cancel)
    cancel.set_defaults(run=_cancel)

    results = commands.add_parser("results", help="list a job's result files, or download them with --out")
    results.add_argument("job_id", metavar="JOB", help="job id")
    _service_options(results)
    results.add_argument("--out", type=Path, help="download every result into this folder (checked by SHA-256)")
    results.set_defaults(run=_results)

    run = commands.add_parser(
        "run", help="run a measurement program on a part; print its characteristics and verdict",
        description="Runs PROGRAM (its current version, or --version) on the part, follows the job and prints each "
                    "characteristic with its tolerance and verdict, then the overall verdict. Exit status: 0 ok, "
                    "1 nok, 2 not evaluable or an error (the job failed, the service refused the run or cannot be "
                    "reached).")
    run.add_argument("program", help="program name")
    run.add_argument("--serial", required=True, help="serial number of the measured part")
    run.add_argument("--part", dest="part_id", help="part (article) number")
    run.add_argument("--context", action="append", metavar="KEY=VALUE", default=[],
                     help="a fact kept with the result, e.g. order=A-1020 (repeatable)")
    run.add_argument("--version", type=int, help="program version (default: the current one)")
    _service_options(run)
    _follow_options(run)
    run.set_defaults(run=_run_program)

    jobs = commands.add_parser("jobs", help="list the jobs of a running service")
    _service_options(jobs)
    jobs.add_argument("--state", action="append", help="only jobs in this state (repeatable)")
    jobs.add_argument("--limit", type=int, default=20)
    jobs.set_defaults(run=_jobs)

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


def _default_server() -> str:
    return os.environ.get("OMM3D_URL", "http://127.0.0.1:8000")


def _service_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", default=_default_server(), help="service URL (or $OMM3D_URL)")
    parser.add_argument("--key", default=os.environ.get("OMM3D_API_KEY"), help="API key (or $OMM3D_API_KEY)")


def _follow_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="download every result into this folder (checked first)")
    parser.add_argument("--cancel-on-interrupt", action="store_true",
                        help="Ctrl-C cancels the job (default: the job goes on, and the command says how to "
                             "follow, cancel or download it)")


def _job_options(parser: argparse.ArgumentParser) -> None:
    """The options of every command that submits a job; the camera and light ones only where they apply."""
    _service_options(parser)
    parser.add_argument("--z", dest="z_um", metavar="Z_UM",
                        help="stage heights in µm: START:STOP:STEP or a list 0,5,10 (negative: --z=-10:40:2)")
    parser.add_argument("--outputs", help="comma-separated: sff,eff")
    parser.add_argument("--spec", help="further spec fields as a JSON object, or @FILE")
    _follow_options(parser)


def _job_spec(args: argparse.Namespace, kind: str) -> dict:
    """The job spec from the command line; the service validates it and names any bad field."""
    spec: dict = {"kind": kind}
    if args.spec:
        text = Path(args.spec[1:]).read_text(encoding="utf-8") if args.spec.startswith("@") else args.spec
        try:
            extra = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--spec: not valid JSON: {exc}") from None
        if not isinstance(extra, dict):
            raise ValueError("--spec: must be a JSON object of spec fields")
        spec.update(extra)
    if args.z_um:
        spec["z_um"] = _parse_z(args.z_um)
    for name in ("exposure_us", "gain_db"):
        if getattr(args, name, None) is not None:
            spec[name] = getattr(args, name)
    if getattr(args, "light", None):
        spec["light"] = dict(_parse_level(item) for item in args.light)
    if args.outputs:
        spec["outputs"] = [item.strip() for item in args.outputs.split(",") if item.strip()]
    return spec


def _parse_z(text: str) -> dict | list:
    try:
        if ":" in text:
            start, stop, step = (float(part) for part in text.split(":"))
            return {"start": start, "stop": stop, "step": step}
        return [float(part) for part in text.split(",")]
    except ValueError:
        raise ValueError(f"--z: expected START:STOP:STEP or a list like 0,5,10 (µm), got {text!r}") from None


def _parse_level(text: str) -> tuple[str, float]:
    channel, _, pct = text.partition("=")
    try:
        return channel.strip(), float(pct)
    except ValueError:
        raise ValueError(f"--light: expected CHANNEL=PERCENT like A=40, got {text!r}") from None


def _client(args: argparse.Namespace) -> Client:
    if not args.key:
        raise ValueError("--key: an API key is needed (or set OMM3D_API_KEY)")
    return Client(args.server, args.key)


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

    serve(args.config, host=args.host, port=args.port, data_dir=args.data_dir,
          startup_key=not args.no_startup_key, max_connections=args.max_connections,
          header_timeout_s=args.header_timeout, keep_alive_s=args.keep_alive, max_header_bytes=args.max_header_bytes,
          allowed_hosts=[h.strip() for h in args.allowed_hosts.split(",") if h.strip()] if args.allowed_hosts else None,
          min_free_bytes=int(args.min_free_mb * (1 << 20)))
    return 0


def _keys_create(args: argparse.Namespace) -> int:
    from service.auth import create_key
    from service.store import utc

    secret, record = create_key(args.data_dir, args.role, args.label, args.expires_in_days)
    expiry = "" if record.expires_at is None else f", expires {utc(record.expires_at).isoformat(timespec='seconds')}"
    print(f"{secret}  (id {record.id}, role {record.role}{expiry}; shown once)")
    return 0


def _keys_list(args: argparse.Namespace) -> int:
    import time

    from service.auth import list_keys

    for record in list_keys(args.data_dir):
        state = ("revoked" if record.revoked_at is not None else "expired" if record.expires_at is not None
                 and record.expires_at <= time.time() else "active")
        print(f"{record.id}  {record.role:<8}  {state:<7}  {record.label}")
    return 0


def _keys_revoke(args: argparse.Namespace) -> int:
    from service.auth import revoke_key

    revoke_key(args.data_dir, args.key_id)
    print(f"revoked {args.key_id}")
    return 0


def _retention(args: argparse.Namespace) -> int:
    from service import retention
    from service.auth import CLI
    from service.files import DataDir
    from service.store import Store

    config = load_config(args.config)
    store = Store.configured(args.data_dir, config.jobstore)
    try:
        report = retention.apply(store, DataDir(args.data_dir, config.storage), config.retention,
                                 dry_run=args.dry_run, actor=CLI)
    finally:
        store.close()
    verb = "would delete" if args.dry_run else "deleted"
    for what in ("jobs", "uploads", "raw"):
        for ident in getattr(report, what):
            print(f"{verb} {'raw data of ' if what == 'raw' else ''}{ident}")
    for ident in report.skipped:
        print(f"kept {ident}: a queued or running job reads it")
    print(f"{verb} {len(report.jobs)} jobs, {len(report.uploads)} uploads, raw data of {len(report.raw)} jobs: "
          f"{report.freed_bytes / (1 << 20):.1f} MiB")
    return 0


def _measure(args: argparse.Namespace) -> int:
    spec = _job_spec(args, args.kind)
    _check_spec(spec)
    _prepare_out(args.out)
    client = _client(args)
    return _finish(args, client, _follow_job(args, client, client.submit(spec).id))


def _process(args: argparse.Namespace) -> int:
    if not args.stack.is_file():
        raise ValueError(f"{args.stack}: no such file (a stack to try: docs/samples/step-30um.tiff, taken at "
                         f"--z=-10:40:5 with --px-um 0.69)")
    spec = _job_spec(args, "process")
    if "z_um" not in spec:
        raise ValueError("--z: the heights of the stack's slices are needed")
    if args.px_um is not None:
        spec["px_um"] = args.px_um
    _check_spec({**spec, "upload": "u_000000000000"})  # before the upload; any id passes the id's own check
    _prepare_out(args.out)
    client = _client(args)
    spec["upload"] = client.upload(args.stack).id
    return _finish(args, client, _follow_job(args, client, client.submit(spec).id))


def _follow(args: argparse.Namespace) -> int:
    _prepare_out(args.out)
    client = _client(args)
    return _finish(args, client, _follow_job(args, client, args.job_id))


def _cancel(args: argparse.Namespace) -> int:
    job = _client(args).cancel(args.job_id)
    print(f"job {job.id} {job.state.value}" + ("" if job.state.finished else "; it stops at its next slice"))
    return 0


def _results(args: argparse.Namespace) -> int:
    client = _client(args)
    if args.out is None:
        for item in client.results(args.job_id).items:
            print(f"{item.name:<20} {item.size_bytes:>12} B  {item.description}")
        return 0
    _prepare_out(args.out)
    files = client.download_all(args.job_id, args.out)
    print(f"{len(files)} result(s) of job {args.job_id} in {args.out}")
    return 0


def _check_spec(spec: dict) -> None:
    """Validate ``spec`` here as the service would, naming each bad field as the user wrote it (``z_um.step``, not
    pydantic's ``zsweep.z_um.range.step``), so that nothing is submitted or measured on a spec that will fail."""
    from service.errors import describe  # FastAPI's import cost only for the commands that submit

    try:
        TypeAdapter(JobSpec).validate_python(spec)
    except ValidationError as exc:
        raise ValueError("; ".join("{}: {}".format(*describe(error, spec)) for error in exc.errors())) from None


def _prepare_out(out: Path | None) -> None:
    """Create ``--out`` and check that a file can be written in it, before anything is submitted or measured."""
    if out is None:
        return
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise ValueError(f"--out {out}: cannot write results there ({exc.strerror or exc})") from None


def _follow_job(args: argparse.Namespace, client: Client, job_id: str) -> Job:
    """Show ``job_id``'s progress until it ends; returns the finished job.

    Ctrl-C does not stop the job (a measurement is the instrument's, not this terminal's): it says so and how to
    go on, or with ``--cancel-on-interrupt`` cancels the job; either way :class:`_Interrupted` ends the command.
    """
    try:
        with _Progress(sys.stderr) as progress:
            return client.wait(job_id, on_event=progress.show)
    except KeyboardInterrupt:
        if args.cancel_on_interrupt:
            job = client.cancel(job_id)
            print(f"\nomm3d: interrupted; job {job_id} cancelled" + ("" if job.state.finished else
                                                                     " (it stops at its next slice)"),
                  file=sys.stderr)
        else:
            # The commands as the user can paste them: with --server unless it is the one they would use anyway.
            there = "" if args.server == _default_server() else f" --server {args.server}"
            print(f"\nomm3d: interrupted; job {job_id} goes on in the service. Follow it: omm3d follow {job_id}{there}; "
                  f"cancel it: omm3d cancel {job_id}{there}; results later: omm3d results {job_id}{there} --out DIR",
                  file=sys.stderr)
        raise _Interrupted() from None


def _finish(args: argparse.Namespace, client: Client, job: Job) -> int:
    """Download a succeeded job's results into ``--out`` and say where; a job that did not succeed is an error."""
    if job.state.value != "succeeded":
        print(f"omm3d: job {job.id} {job.state.value}: {job.error or 'no reason given'}", file=sys.stderr)
        return EXIT_ERROR
    if args.out:
        client.download_all(job.id, args.out)
    print(f"job {job.id} succeeded" + (f"; results in {args.out}" if args.out else ""))
    return 0


class _Progress:
    """A job's progress on ``stream``.

    On a terminal a tqdm bar per phase: phase, slices done of all, elapsed and time left. Otherwise (a log, a
    pipe) a plain line at each change of state or phase and each further tenth of the job, so a 600-slice sweep
    writes about a dozen lines instead of 600 carriage-return updates. Warnings are lines in both.
    """

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.terminal = stream.isatty()
        self.bar = None
        self.last: tuple[str, str, int] | None = None

    def __enter__(self) -> "_Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    def show(self, event: JobEvent) -> None:
        if event.type == "warning" and event.message:
            self._write(f"omm3d: warning: {event.message}")
        if self.terminal:
            self._update_bar(event)
            return
        progress = event.progress
        key = (event.state.value, progress.phase, int(10 * progress.fraction))
        if key != self.last:
            self.last = key
            slices = f", slice {progress.done} of {progress.total}" if progress.total else ""
            eta = "" if progress.eta_s is None else f", about {progress.eta_s:.0f} s left"
            self._write(f"job {event.job} {event.state.value:<9} {progress.phase:<10} "
                        f"{100 * progress.fraction:5.1f} %{slices}{eta}")

    def _update_bar(self, event: JobEvent) -> None:
        from tqdm import tqdm

        progress = event.progress
        if not progress.total:  # queued, or a job that does not count slices: its state is all there is to show
            key = (event.state.value, progress.phase, 0)
            if key != self.last:
                self.last = key
                self._write(f"job {event.job} {event.state.value} {progress.phase}")
            return
        if self.bar is None:
            # A pty that reports no size (0 columns, e.g. under `script` or a CI runner) would get an empty bar.
            try:
                sized = os.get_terminal_size(self.stream.fileno()).columns > 0
            except (OSError, ValueError):
                sized = False
            self.bar = tqdm(file=self.stream, unit="slice", dynamic_ncols=sized, ncols=None if sized else 100,
                            bar_format="{desc}: {percentage:5.1f} %|{bar}| {n_fmt}/{total_fmt} slices "
                                       "[{elapsed}, {remaining} left{postfix}]")
        if progress.phase not in (self.bar.desc, "done"):  # a bar per phase, so that the time left is the phase's
            self.bar.reset(total=progress.total)
            self.bar.set_description_str(progress.phase, refresh=False)
        self.bar.total = progress.total
        self.bar.set_postfix_str("" if progress.eta_s is None else f"service: about {progress.eta_s:.0f} s",
                                 refresh=False)
        self.bar.update(progress.done - self.bar.n)
        if event.state.finished:
            self.bar.set_description_str(event.state.value)

    def _write(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)


RUN_EXIT = {"ok": 0, "nok": 1, "not_evaluable": 2}
"""``omm3d run``'s exit status by overall verdict; 2 also for a run that failed or was refused."""


def _run_program(args: argparse.Namespace) -> int:
    bad = [item for item in args.context if "=" not in item]
    if bad:
        print(f"omm3d: --context: expected KEY=VALUE like order=A-1020, got {bad[0]!r}", file=sys.stderr)
        return 2
    context = dict(item.split("=", 1) for item in args.context)
    try:
        _prepare_out(args.out)
        client = _client(args)
        queued = client.run_program(args.program, args.serial, part_id=args.part_id, context=context,
                                    version=args.version)
        job = _follow_job(args, client, queued.id)
        if job.state.value == "succeeded" and args.out:
            client.download_all(job.id, args.out)
    except (ApiError, ValueError, ValidationError, httpx.TransportError) as exc:
        print(f"omm3d: {_one_line(exc, args.server)}", file=sys.stderr)
        return 2
    if job.state.value != "succeeded" or job.verdict is None:
        print(f"omm3d: job {job.id} {job.state.value}: {job.error}", file=sys.stderr)
        return 2
    print(_characteristics_table(job.characteristics))
    ref = job.program
    print(f"overall: {job.verdict}  (program {ref.name} v{ref.version}, sha256 {ref.sha256[:12]}, serial "
          f"{ref.serial}, job {job.id})" + (f"; results in {args.out}" if args.out else ""))
    return RUN_EXIT[job.verdict]


def _characteristics_table(characteristics) -> str:
    def number(value: float | None) -> str:
        return "-" if value is None else f"{value:.6g}"

    header = ("characteristic", "value", "unit", "uncertainty", "nominal", "lower", "upper", "verdict")
    rows = [header] + [(c.name, number(c.value), c.unit, number(c.uncertainty), number(c.nominal), number(c.lower),
                        number(c.upper), c.verdict or "-") for c in characteristics]
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows]
    reasons = [f"  {c.name}: {c.reason}" for c in characteristics if c.reason]
    return "\n".join(lines + (["not evaluable:"] + reasons if reasons else []))


def _jobs(args: argparse.Namespace) -> int:
    page = _client(args).jobs(state=args.state, limit=args.limit)
    for job in page.items:
        print(f"{job.id}  {job.kind:<9}  {job.state.value:<11}  {job.error or ''}")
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
        instrument.start_move(args.z_um).wait()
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
    _prepare_out(args.out)

    def grab(instrument: Instrument) -> None:
        camera = instrument.camera
        instrument.apply_camera_config()
        frames = camera.grab(args.n, timeout_s=instrument.config.camera.timeout_s)
        records = []
        for index, frame in enumerate(frames):
            name = f"frame_{index:04d}.tiff"
            with atomic_path(args.out / name) as tmp:
                tifffile.imwrite(tmp, frame.image)
            records.append({"file": name, **frame.metadata()})
        text = _dumps({"camera": _camera_identity(camera), "frames": records}, indent=2, default=str)
        write_bytes(args.out / "frames.json", text.encode("utf-8"))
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


def _emulate(args: argparse.Namespace) -> int:
    from drivers.emulation import serve

    serve(args.device, pty=args.pty, tcp_port=args.tcp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
