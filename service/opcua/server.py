"""The OPC UA server: one VisionSystemType (OPC 40100-1) on the service's queue, programs, results and head.

It runs in a thread of its own with its own asyncio loop, so neither the HTTP loop nor this one waits behind the
other, and calls the same objects the HTTP routers do: jobs are submitted through
:func:`service.routers.jobs.submit_job` (the admission of ``POST /api/v1/jobs``), cancelled through
:meth:`service.queue.JobQueue.cancel`, the head stopped and reset through :class:`drivers.instrument.Instrument`.
The job queue's events reach it through :meth:`service.events.EventBus.listen`, whoever started the job.

The Machine Vision types come from the official NodeSet2 XML shipped beside this module (OPC Foundation, MIT); the
instance ``VisionSystem`` is made from ``VisionSystemType`` with every optional part, and every method this server
does not implement answers Bad_NotImplemented. docs/opcua.md describes the address space and the mapping.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from asyncua import Node, Server, ua
from asyncua.common.instantiate_util import instantiate
from asyncua.common.structures104 import load_data_type_definitions
from pydantic import ValidationError
from starlette.responses import Response

from api_schemas.jobs import ProgramSpec
from drivers.config import OpcUaConfig
from service.deps import Service
from service.errors import ApiError
from service.opcua import model
from service.opcua.auth import CALLER, ApiKeyUserManager, CallerRuleset, caller_may
from service.opcua.certs import client_trust_list, server_certificate
from service.routers.jobs import job_resource, submit_job
from service.store import JobRecord

log = logging.getLogger("omm3d.opcua")

NODESET = Path(__file__).with_name("Opc.Ua.MachineVision.NodeSet2.xml")
NAMESPACE = "urn:omm3d:head"
POLL_S = 0.25
"""How often the head's status and the hardware lane are read for the live variables and the state machine."""
UNANSWERED_POLLS = 3
"""Status reads in a row a device must miss to be a fault: one slow answer on a loaded machine is none."""
_POLICIES = {"Basic256Sha256_SignAndEncrypt": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
             "Basic256Sha256_Sign": ua.SecurityPolicyType.Basic256Sha256_Sign,
             "None": ua.SecurityPolicyType.NoSecurity}
_START_ARGS = ("MeasId", "PartId", "RecipeId", "ProductId", "Parameters")
_RECIPE_LIST_ARGS = ("ExternalId", "ProductId", "IsPrepared", "MaxResults", "StartIndex", "Timeout")
_RESULT_LIST_ARGS = ("ResultState", "MeasId", "PartId", "ExternalRecipeId", "InternalRecipeId",
                     "ExternalConfigurationId", "InternalConfigurationId", "ProductId", "JobId", "MaxResults",
                     "StartIndex", "Timeout")
RESULT_LIST_SCAN = 1000
"""GetResultListFiltered searches the newest results this many deep."""
_SPEC_FIELDS = {"serial": 1, "program": 2, "version": 2, "sha256": 2, "part_id": 3, "context": 4}
"""Which StartSingleJob argument a refused field of the program run came from."""


class MethodRefused(Exception):
    """A method call that fails with ``status``; ``argument`` (an index) names the input argument at fault."""

    def __init__(self, status: int, message: str, argument: int | None = None,
                 argument_status: int | None = None) -> None:
        self.status = status
        self.argument = argument
        self.argument_status = argument_status if argument_status is not None else status
        super().__init__(message)


class OpcUaServer:
    """The OPC UA door of ``svc``: :meth:`start` serves at ``config``'s endpoint, :meth:`stop` ends it.

    ``http_url`` is the HTTP API's base URL, for the URLs of result files.
    """

    def __init__(self, svc: Service, config: OpcUaConfig, *, http_url: str | None = None) -> None:
        self.svc = svc
        self.config = config
        self.http_url = (config.http_url or http_url or "").rstrip("/")
        self.endpoint = f"opc.tcp://{config.host}:{config.port}/omm3d"
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._ready = threading.Event()
        self._failure: BaseException | None = None
        self._fault: str | None = None
        """A hardware job's device failure, until Reset."""
        self._unanswered: str | None = None
        """The devices that did not answer the last UNANSWERED_POLLS status reads (cleared when they answer)."""
        self._misses = 0
        self._running: set[str] = set()
        """The hardware jobs whose start was announced (a job may report ``running`` more than once)."""
        self._values: dict[str, Any] = {}

    # -- lifecycle (called from the service's thread) ---------------------------------------------------------
    def start(self, timeout_s: float = 60.0) -> None:
        """Serve; returns once the endpoint listens. Raises ``RuntimeError`` with the reason if it cannot."""
        self._thread = threading.Thread(target=self._run, name="omm3d-opcua", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"opcua: the server did not start within {timeout_s} s")
        if self._failure is not None:
            raise RuntimeError(f"opcua: cannot serve at {self.endpoint}: {self._failure}") from self._failure

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._loop is not None and self._stopping is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stopping.set)
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported to start(); after start, logged
            if not self._ready.is_set():
                self._failure = exc
                self._ready.set()
            else:
                log.exception("OPC UA server failed")

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        self.server = await self._make_server()
        await self._build()
        events: asyncio.Queue[dict] = asyncio.Queue()

        def hand_over(event: dict) -> None:  # in a worker thread: it must neither block nor raise
            try:
                self._loop.call_soon_threadsafe(events.put_nowait, event)
            except RuntimeError:  # the loop has closed: the server is stopping and nobody listens
                pass
        unlisten = self.svc.bus.listen(hand_over)
        try:
            async with self.server:
                await self._refresh()
                log.info("OPC UA server at %s", self.endpoint)
                self._ready.set()
                tasks = [asyncio.create_task(self._follow(events)), asyncio.create_task(self._poll())]
                await self._stopping.wait()
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
        finally:
            unlisten()

    async def _make_server(self) -> Server:
        config = self.config
        server = Server(user_manager=ApiKeyUserManager(self.svc.store, allow_anonymous=config.allow_anonymous))
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name(f"omm3d: {self.svc.instrument.config.name}")
        application_uri = f"urn:omm3d:{self.svc.instrument.config.name.replace(' ', '-')}"
        await server.set_application_uri(application_uri)
        policies = [_POLICIES[p] for p in config.security_policies]
        if any(p != ua.SecurityPolicyType.NoSecurity for p in policies):
            cert, key = server_certificate(self.svc.data.root, application_uri)
            await server.load_certificate(str(cert))
            await server.load_private_key(str(key))
        if config.client_certificates == "trusted":
            server.set_certificate_validator(await client_trust_list(self.svc.data.root))
        server.set_security_policy(policies, permission_ruleset=CallerRuleset())
        tokens = [ua.UserNameIdentityToken] + ([ua.AnonymousIdentityToken] if config.allow_anonymous else [])
        server.set_identity_tokens(tokens)
        return server

    # -- the address space -----------------------------------------------------------------------------------
    async def _build(self) -> None:
        server = self.server
        await server.import_xml(str(NODESET))
        self.mv = await server.get_namespace_index(model.MV_NAMESPACE)
        self.ns = await server.register_namespace(NAMESPACE)
        await _complete_definitions(server, self.mv)
        (vision, *_) = await instantiate(server.nodes.objects, server.get_node(ua.NodeId(model.VISION_SYSTEM_TYPE,
                                                                                         self.mv)),
                                         bname=ua.QualifiedName("VisionSystem", self.ns), idx=self.ns)
        self.vision = vision
        await vision.set_event_notifier([ua.EventNotifier.SubscribeToEvents])
        machine = await self._child(vision, "VisionStateMachine")
        auto = await self._child(machine, "AutomaticModeStateMachine")
        self.state_nodes = {"top": await self._child(machine, "CurrentState", 0),
                            "auto": await self._child(auto, "CurrentState", 0)}
        handlers: dict[ua.NodeId, Callable] = {}
        for parent, names in ((machine, {"Halt": self._halt, "Reset": self._reset,
                                         "SelectModeAutomatic": self._select_mode_automatic}),
                              (auto, {"StartSingleJob": self._start_single_job, "Abort": self._abort,
                                      "Stop": self._stop_jobs}),
                              (await self._child(vision, "RecipeManagement"),
                               {"GetRecipeListFiltered": self._recipe_list}),
                              (await self._child(vision, "ResultManagement"),
                               {"GetResultById": self._result_by_id, "GetResultListFiltered": self._result_list,
                                "GetResultComponentsById": self._result_components})):
            for name, handler in names.items():
                handlers[(await self._child(parent, name)).nodeid] = handler
        for method in await _descendants(vision, ua.NodeClass.Method):
            server.link_method(method, self.guarded(handlers.get(method.nodeid, _not_implemented), method))
        await self._live_variables()
        self.generators = {name: await server.get_event_generator(ua.NodeId(type_id, self.mv), vision.nodeid)
                           for name, type_id in (("result", model.RESULT_READY_EVENT_TYPE),
                                                 ("started", model.JOB_STARTED_EVENT_TYPE),
                                                 ("ready", model.READY_EVENT_TYPE),
                                                 ("info", model.DIAGNOSTIC_INFO_EVENT_TYPE))}

    def _type(self, name: str) -> type:
        """The Python class of a Machine Vision structure (by NodeId: the subtypes of BinaryIdBaseDataType share a
        name in asyncua's ``ua`` module with their base)."""
        return ua.get_type(ua.NodeId(model.DATA_TYPES[name], self.mv))

    async def _child(self, parent: Node, name: str, ns: int | None = None) -> Node:
        return await parent.get_child(ua.QualifiedName(name, self.mv if ns is None else ns))

    async def _live_variables(self) -> None:
        """omm3d's own variables under ``VisionSystem/Head`` (this server's namespace): what a PLC polls."""
        head = await self.vision.add_object(ua.NodeId("Head", self.ns), ua.QualifiedName("Head", self.ns))
        self.live: dict[str, tuple[Node, ua.VariantType]] = {}
        status = await asyncio.to_thread(self.svc.instrument.status)
        specs = [("StagePosition_um", ua.VariantType.Double, 0.0), ("StageOnTarget", ua.VariantType.Boolean, False),
                 ("EmergencyStopped", ua.VariantType.Boolean, False), ("LightOn", ua.VariantType.Boolean, False),
                 ("CurrentJobId", ua.VariantType.String, ""), ("JobProgress", ua.VariantType.Double, 0.0),
                 ("LastJobId", ua.VariantType.String, ""), ("LastVerdict", ua.VariantType.String, "")]
        specs += [(f"LightIntensity_{ch}_pct", ua.VariantType.Double, 0.0) for ch in sorted(status.light or {})]
        for name, kind, initial in specs:
            node = await head.add_variable(ua.NodeId(f"Head.{name}", self.ns), ua.QualifiedName(name, self.ns),
                                           ua.Variant(initial, kind))
            self.live[name] = node, kind
        last = self.svc.store.list_jobs(["succeeded", "failed", "cancelled", "interrupted"], "program", 1)[0]
        if last:
            await self._set("LastJobId", last[0].id)
            await self._set("LastVerdict", (last[0].evaluation or {}).get("verdict") or "")

    async def _set(self, name: str, value: Any) -> None:
        """Write a live variable when its value changed (a subscription is told of changes, not of polls)."""
        if self._values.get(name) != value:
            self._values[name] = value
            node, kind = self.live[name]
            await node.write_value(ua.Variant(value, kind))

    # -- state -----------------------------------------------------------------------------------------------
    def _head(self) -> model.HeadState:
        active, _ = self.svc.store.list_jobs(["queued", "running"], limit=200)
        return model.HeadState(started=True, halted=self.svc.instrument.emergency_stopped,
                               fault=self._fault or self._unanswered,
                               executing=any(j.lane == "hardware" for j in active))

    async def _refresh(self) -> tuple[str, str | None]:
        top, auto = model.vision_states(await asyncio.to_thread(self._head))
        await self._show_state("top", top)
        await self._show_state("auto", auto)
        return top, auto

    async def _show_state(self, which: str, state: str | None) -> None:
        if self._values.get(which, "-") == state:
            return
        self._values[which] = state
        node = self.state_nodes[which]
        await node.write_value(ua.LocalizedText(state or ""))
        state_id = await node.get_child(ua.QualifiedName("Id", 0))
        await state_id.write_value(ua.NodeId(model.STATE_IDS[state], self.mv) if state else ua.NodeId())
        log.info("OPC UA %s state: %s", "VisionStateMachine" if which == "top" else "AutomaticMode", state)

    async def _poll(self) -> None:
        while True:
            try:
                status = await asyncio.to_thread(self.svc.instrument.status)
                await self._check_answers(status)
                stage, light = status.stage or {}, status.light or {}
                await self._set("StagePosition_um", float(stage.get("position_um", 0.0)))
                await self._set("StageOnTarget", bool(stage.get("on_target", False)))
                await self._set("EmergencyStopped", status.emergency_stopped)
                await self._set("LightOn", any(ch.get("on") for ch in light.values()))
                for channel, state in light.items():
                    if f"LightIntensity_{channel}_pct" in self.live:
                        await self._set(f"LightIntensity_{channel}_pct", float(state.get("intensity_pct", 0.0)))
                await self._refresh()
            except asyncio.CancelledError:
                raise
            except Exception:  # a poll that failed must not end the polling
                log.exception("OPC UA status poll")
            await asyncio.sleep(POLL_S)

    async def _check_answers(self, status: Any) -> None:
        unhealthy = "; ".join(f"{name}: {h.message}" for name, h in status.health.items() if not h.ok)
        self._misses = self._misses + 1 if unhealthy else 0
        if self._misses >= UNANSWERED_POLLS and self._unanswered is None:
            await self._inform(f"device fault: {unhealthy}", 700)
        self._unanswered = unhealthy if self._misses >= UNANSWERED_POLLS else None

    async def _follow(self, events: asyncio.Queue) -> None:
        """Hand the job queue's events on: state machine, JobStarted, ResultReady, Ready, progress."""
        while True:
            event = await events.get()
            try:
                await self._on_event(event)
            except Exception:
                log.exception("OPC UA event %s", event)

    async def _on_event(self, event: dict) -> None:
        job = await asyncio.to_thread(self.svc.store.job, event["job"])
        if job is None:
            return
        if job.lane == "hardware" and event["type"] == "progress":
            await self._set("JobProgress", float(event["progress"]["fraction"]))
            return
        if event["type"] != "state":
            return
        # The state the event announces: the stored one may already be later (a job that ended since), and each
        # state is announced once.
        state = event["state"]
        if state == "running" and job.lane == "hardware":
            await self._set("CurrentJobId", job.id)
            await self._set("JobProgress", 0.0)
        fault = model.device_fault(state, job.lane, job.error)
        if fault is not None and self._fault is None:
            self._fault = fault
            await self._inform(f"device fault in job {job.id}: {fault}", 700)
        _, auto = await self._refresh()
        if state == "running" and job.lane == "hardware" and job.id not in self._running:
            self._running.add(job.id)
            await self._fire("started", job, f"job {job.id} started")
        if state in model.RESULT_STATES:
            self._running.discard(job.id)
            if job.lane == "hardware" and self._values.get("CurrentJobId") == job.id:
                await self._set("CurrentJobId", "")
            if job.kind == "program":
                await self._set("LastJobId", job.id)
                await self._set("LastVerdict", (job.evaluation or {}).get("verdict") or "")
            await self._result_ready(job)
        # Ready once the hardware job that ended leaves nothing to execute. Not "when this handler sees the state
        # change": the status poll may have shown Ready already (it reads the store, which is ahead of the events).
        if state in model.RESULT_STATES and job.lane == "hardware" and auto == "Ready":
            await self._fire("ready", job, "ready for the next job")

    # -- events ----------------------------------------------------------------------------------------------
    async def _fire(self, name: str, job: JobRecord | None, message: str, severity: int = 100,
                    **fields: Any) -> None:
        generator = self.generators[name]
        if job is not None:
            fields.setdefault("JobId", ua.JobIdDataType(Id=job.id))
        for field, value in fields.items():
            if isinstance(value, ua.Variant):
                # asyncua finds no variant type for the Machine Vision properties of built-in types (their
                # DataTypes are aliases in the NodeSet2): the event carries the value's own.
                generator.event.data_types[field] = value.VariantType
                value = value.Value
            setattr(generator.event, field, value)
        generator.event.Severity = severity
        await generator.trigger(message=message)

    async def _inform(self, message: str, severity: int = 500) -> None:
        """A VisionDiagnosticInfo event: why a method failed (OPC 40100-1, 11.5: every failed call is reported),
        a fault."""
        log.warning("OPC UA: %s", message)
        await self._fire("info", None, message, severity)

    async def _result_ready(self, job: JobRecord) -> None:
        result = await asyncio.to_thread(self._result, job)
        content = await asyncio.to_thread(self._content, job)
        await self._fire("result", job, f"result of job {job.id}: {job.state}", ResultId=result.ResultId,
                         IsPartial=ua.Variant(False, ua.VariantType.Boolean),
                         IsSimulated=ua.Variant(result.IsSimulated, ua.VariantType.Boolean),
                         ResultState=ua.Variant(result.ResultState, ua.VariantType.Int32),
                         CreationTime=ua.Variant(result.CreationTime, ua.VariantType.DateTime),
                         MeasId=result.MeasId, PartId=result.PartId, ProductId=result.ProductId,
                         InternalRecipeId=result.InternalRecipeId, ExternalRecipeId=result.ExternalRecipeId,
                         ResultContent=ua.Variant([content], ua.VariantType.String))

    # -- results ---------------------------------------------------------------------------------------------
    def _result(self, job: JobRecord) -> Any:
        """The job's ResultDataType (ResultId = JobId: one result per job)."""
        spec = job.spec if job.kind == "program" else {}
        recipe = self._type("RecipeIdInternalDataType")(Id=job.program or "", Version=str(job.program_version or ""),
                                             Hash=bytes.fromhex(job.program_sha256 or ""),
                                             HashAlgorithm="SHA-256" if job.program_sha256 else None)
        finished = datetime.fromtimestamp(job.finished_at or job.created_at, tz=timezone.utc)
        started = datetime.fromtimestamp(job.started_at or job.created_at, tz=timezone.utc)
        return ua.ResultDataType(
            ResultId=ua.ResultIdDataType(Id=job.id), HasTransferableDataOnFile=bool(self.svc.store.results(job.id)),
            IsPartial=False, IsSimulated=self.svc.instrument.simulator is not None,
            ResultState=model.RESULT_STATES[job.state],
            MeasId=ua.MeasIdDataType(Id=str(spec.get("context", {}).get("meas_id", ""))),
            PartId=ua.PartIdDataType(Id=spec.get("serial", "")),
            ExternalRecipeId=self._type("RecipeIdExternalDataType")(Id=job.program or ""), InternalRecipeId=recipe,
            ProductId=ua.ProductIdDataType(Id=spec.get("part_id") or ""),
            ExternalConfigurationId=self._type("ConfigurationIdDataType")(Id=""),
            InternalConfigurationId=self._type("ConfigurationIdDataType")(Id=""),
            JobId=ua.JobIdDataType(Id=job.id), CreationTime=finished,
            ProcessingTimes=ua.ProcessingTimesDataType(StartTime=started, EndTime=finished))

    def _content(self, job: JobRecord) -> str:
        """The result's content as one JSON document: state, error, verdict, characteristics, and the result files
        with their HTTP URLs (the API key is needed to download them)."""
        resource = job_resource(job).model_dump(mode="json")
        files = [{"name": r.name, "media_type": r.media_type, "size_bytes": r.size_bytes, "sha256": r.sha256,
                  "url": f"{self.http_url}/api/v1/jobs/{job.id}/results/{r.name}"}
                 for r in self.svc.store.results(job.id)]
        return json.dumps({"job": job.id, "kind": job.kind, "state": job.state, "error": job.error,
                           "verdict": resource["verdict"], "characteristics": resource["characteristics"],
                           "files": files, "job_url": f"{self.http_url}/api/v1/jobs/{job.id}"})

    def _finished_job(self, result_id: Any) -> JobRecord:
        job_id = getattr(result_id, "Id", None)
        if not isinstance(job_id, str):
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument, "ResultId: not a ResultIdDataType", 0,
                                ua.StatusCodes.BadTypeMismatch)
        job = self.svc.store.job(job_id)
        if job is None or job.state not in model.RESULT_STATES:
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument, f"ResultId: no result {job_id!r}", 0,
                                ua.StatusCodes.BadNotFound)
        return job

    # -- methods ---------------------------------------------------------------------------------------------
    def _require(self, role: str) -> None:
        if not caller_may(self.svc.store, role):
            user = CALLER.get()
            raise MethodRefused(ua.StatusCodes.BadUserAccessDenied,
                                f"this needs the {role} role; {user.name if user else 'the session'} is "
                                f"{user.omm3d_role if user else 'not authenticated'}")

    async def _start_single_job(self, *args: Any) -> list[ua.Variant]:
        self._require("operator")
        _argument_count(args, _START_ARGS)
        meas, part, recipe, product, parameters = args
        ids = [_identifier(value, _START_ARGS, i) for i, value in enumerate((meas, part, recipe, product))]
        if not ids[2]:
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument,
                                "RecipeId: give the name of a program (RecipeManagement.GetRecipeListFiltered "
                                "lists them)", 2)
        top, auto = await self._refresh()
        if top != "Operational":
            raise MethodRefused(ua.StatusCodes.BadInvalidState, f"not ready: the vision system is {top}")
        if auto != "Ready":
            raise MethodRefused(ua.StatusCodes.BadInvalidState,
                                f"busy: a job runs on the head (AutomaticMode is {auto}); Abort it or wait for "
                                "Ready")
        fields: dict[str, Any] = {"kind": "program", "program": ids[2], "serial": ids[1],
                                  "part_id": ids[3] or None, "context": _context(parameters, ids[0])}
        version = getattr(recipe, "Version", None)
        digest = getattr(recipe, "Hash", None)
        if version:
            fields["version"] = version
        if digest:
            fields["sha256"] = digest.hex() if isinstance(digest, bytes) else digest
        try:
            spec = ProgramSpec.model_validate(fields)
        except ValidationError as exc:
            error = exc.errors()[0]
            name = str(error["loc"][0]) if error["loc"] else "program"
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument,
                                f"{_START_ARGS[_SPEC_FIELDS.get(name, 4)]}: {name}: {error['msg']}",
                                _SPEC_FIELDS.get(name, 4)) from None
        key = self.svc.store.key(CALLER.get().key_id)
        try:
            job = await asyncio.to_thread(submit_job, self.svc, spec, key, None, Response())
        except ApiError as exc:
            argument = _SPEC_FIELDS.get(exc.field or "", 2)
            unknown = exc.status in (404, 422) and exc.field in ("program", "version")
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument, f"{_START_ARGS[argument]}: {exc.message}", argument,
                                ua.StatusCodes.BadNotFound if unknown else ua.StatusCodes.BadInvalidArgument
                                ) from None
        log.info("OPC UA StartSingleJob by %s: job %s (program %s)", CALLER.get().name, job.id, ids[2])
        await self._refresh()
        return [ua.Variant(ua.JobIdDataType(Id=job.id)), ua.Variant(0, ua.VariantType.Int32)]

    async def _cancel_hardware_jobs(self, states: tuple[str, ...], method: str) -> list[str]:
        """Cancel the hardware lane's jobs in ``states``, each with the audit line an HTTP cancel writes."""
        actor = CALLER.get().key_id

        def cancel() -> list[str]:
            jobs, _ = self.svc.store.list_jobs(list(states), limit=200)
            ids = [j.id for j in jobs if j.lane == "hardware"]
            for job_id in ids:
                job = self.svc.queue.cancel(job_id)
                self.svc.store.record(actor, "job.cancelled", job_id, f"OPC UA {method}: " + (
                    "asked to stop while running" if job.state == "running" else "cancelled before it started"))
            return ids
        return await asyncio.to_thread(cancel)

    async def _abort(self, *args: Any) -> list[ua.Variant]:
        """Abort: SingleExecution -> Ready; every job of the hardware lane is cancelled (a running one stops at
        its next slice, its raw data kept), since Ready means that none is left."""
        self._require("operator")
        _cause(args)
        _, auto = await self._refresh()
        if auto != "SingleExecution":
            raise MethodRefused(ua.StatusCodes.BadInvalidState, f"Abort: no job to abort (AutomaticMode is {auto})")
        cancelled = await self._cancel_hardware_jobs(("queued", "running"), "Abort")
        log.info("OPC UA Abort by %s: cancelled %s", CALLER.get().name, ", ".join(cancelled))
        return [ua.Variant(0, ua.VariantType.Int32)]

    async def _stop_jobs(self, *args: Any) -> list[ua.Variant]:
        """Stop: the queued hardware jobs are cancelled, the running one finishes; then Ready."""
        self._require("operator")
        _cause(args)
        _, auto = await self._refresh()
        if auto != "SingleExecution":
            raise MethodRefused(ua.StatusCodes.BadInvalidState, f"Stop: nothing executes (AutomaticMode is {auto})")
        await self._cancel_hardware_jobs(("queued",), "Stop")
        return [ua.Variant(0, ua.VariantType.Int32)]

    async def _halt(self, *args: Any) -> list[ua.Variant]:
        """Halt: the emergency stop (stage stopped, light off, acquisition aborted, latched): the head is safe to
        power down. Always executable (OPC 40100-1, 8.2.2.4)."""
        self._require("operator")
        cause, description = _cause(args)
        reason = f"OPC UA Halt by {CALLER.get().name} (cause {cause}{': ' + description if description else ''})"
        await asyncio.to_thread(self.svc.instrument.emergency_stop, reason)
        # After the stop, as HTTP's: the stop never waits for the database's write lock.
        await asyncio.to_thread(self.svc.store.record, CALLER.get().key_id, "instrument.stopped", None, reason)
        await self._refresh()
        return [ua.Variant(0, ua.VariantType.Int32)]

    async def _reset(self, *args: Any) -> list[ua.Variant]:
        """Reset: to Preoperational, releasing the emergency stop and forgetting a job's device fault; from there
        the head is Operational again at once (automatic transition) unless a device still does not answer."""
        self._require("operator")
        _cause(args)
        top, auto = await self._refresh()
        if auto == "SingleExecution":
            raise MethodRefused(ua.StatusCodes.BadInvalidState, "Reset: a job executes; Abort it first")
        await asyncio.to_thread(self.svc.instrument.reset)
        await asyncio.to_thread(self.svc.store.record, CALLER.get().key_id, "instrument.reset", None, "OPC UA Reset")
        self.svc.queue.wake()  # hardware jobs held while the stop was latched may start (as HTTP's reset does)
        self._fault = None
        await self._show_state("auto", None)
        await self._show_state("top", "Preoperational")
        await self._check_answers(await asyncio.to_thread(self.svc.instrument.status))
        await self._refresh()
        log.info("OPC UA Reset by %s from %s", CALLER.get().name, top)
        return [ua.Variant(0, ua.VariantType.Int32)]

    async def _select_mode_automatic(self, *args: Any) -> list[ua.Variant]:
        """The head has the automatic mode only and enters it by itself: in Operational this is a no-op."""
        self._require("operator")
        _argument_count(args, ())
        top, _ = await self._refresh()
        if top != "Operational":
            raise MethodRefused(ua.StatusCodes.BadInvalidState, f"SelectModeAutomatic: the vision system is {top}")
        return [ua.Variant(0, ua.VariantType.Int32)]

    async def _recipe_list(self, *args: Any) -> list[ua.Variant]:
        """Every program's current version as a prepared recipe: Id = name, Version, Hash = SHA-256."""
        self._require("viewer")
        _argument_count(args, _RECIPE_LIST_ARGS)
        wanted = _identifier(args[0], _RECIPE_LIST_ARGS, 0)
        max_results, start = _page(args, 3)
        programs = [p for p in await asyncio.to_thread(self.svc.store.programs) if not wanted or p.name == wanted]
        page = programs[start:start + max_results] if max_results else programs[start:]
        recipe = self._type("RecipeIdInternalDataType")
        recipes = [recipe(Id=p.name, Version=str(p.version), Hash=bytes.fromhex(p.sha256), HashAlgorithm="SHA-256")
                   for p in page]
        return [ua.Variant(start + len(page) >= len(programs), ua.VariantType.Boolean),
                ua.Variant(len(page), ua.VariantType.UInt32), ua.Variant(0, ua.VariantType.UInt32),
                ua.Variant(recipes, ua.VariantType.ExtensionObject), ua.Variant(0, ua.VariantType.Int32)]

    async def _result_by_id(self, *args: Any) -> list[ua.Variant]:
        """The result (ResultDataType) with its content (:meth:`_content`). Handles are not kept (0): a result
        stays as long as its job."""
        self._require("viewer")
        _argument_count(args, ("ResultId", "Timeout"))
        job = await asyncio.to_thread(self._finished_job, args[0])
        result = await asyncio.to_thread(self._result, job)
        result.ResultContent = [ua.Variant(await asyncio.to_thread(self._content, job), ua.VariantType.String)]
        return [ua.Variant(0, ua.VariantType.UInt32), ua.Variant(result), ua.Variant(0, ua.VariantType.Int32)]

    async def _result_list(self, *args: Any) -> list[ua.Variant]:
        """The results (newest first, among the newest RESULT_LIST_SCAN) whose ResultState (0: any), MeasId,
        PartId, ExternalRecipeId, ProductId and JobId are those given (an empty one matches all); the
        configuration ids and InternalRecipeId are not filtered on (the head has one configuration; the recipe's
        name is the external id)."""
        self._require("viewer")
        _argument_count(args, _RESULT_LIST_ARGS)
        if not isinstance(args[0] or 0, int):
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument, "ResultState: an Int32", 0,
                                ua.StatusCodes.BadTypeMismatch)
        wanted = {name: _identifier(args[i], _RESULT_LIST_ARGS, i)
                  for i, name in ((1, "MeasId"), (2, "PartId"), (3, "ExternalRecipeId"), (7, "ProductId"),
                                  (8, "JobId"))}
        state = args[0] or 0
        max_results, start = _page(args, 9)

        def select() -> tuple[list[Any], bool]:
            jobs, _ = self.svc.store.list_jobs(list(model.RESULT_STATES), limit=RESULT_LIST_SCAN,
                                               program=wanted["ExternalRecipeId"] or None)
            found = [r for r in map(self._result, jobs) if (not state or r.ResultState == state) and all(
                not value or getattr(r, name).Id == value for name, value in wanted.items())]
            page = found[start:start + max_results] if max_results else found[start:]
            return page, start + len(page) >= len(found)

        page, complete = await asyncio.to_thread(select)
        return [ua.Variant(complete, ua.VariantType.Boolean), ua.Variant(len(page), ua.VariantType.UInt32),
                ua.Variant(0, ua.VariantType.UInt32), ua.Variant(page, ua.VariantType.ExtensionObject),
                ua.Variant(0, ua.VariantType.Int32)]

    async def _result_components(self, *args: Any) -> list[ua.Variant]:
        self._require("viewer")
        _argument_count(args, ("ResultId", "Timeout"))
        job = await asyncio.to_thread(self._finished_job, args[0])
        r = await asyncio.to_thread(self._result, job)
        content = await asyncio.to_thread(self._content, job)
        return [ua.Variant(r.HasTransferableDataOnFile, ua.VariantType.Boolean), ua.Variant(0, ua.VariantType.UInt32),
                ua.Variant(r.IsPartial, ua.VariantType.Boolean), ua.Variant(r.IsSimulated, ua.VariantType.Boolean),
                ua.Variant(r.ResultState, ua.VariantType.Int32), ua.Variant(r.MeasId), ua.Variant(r.PartId),
                ua.Variant(r.ExternalRecipeId), ua.Variant(r.InternalRecipeId), ua.Variant(r.ProductId),
                ua.Variant(r.ExternalConfigurationId), ua.Variant(r.InternalConfigurationId), ua.Variant(r.JobId),
                ua.Variant(r.CreationTime, ua.VariantType.DateTime), ua.Variant(r.ProcessingTimes),
                ua.Variant([content], ua.VariantType.String), ua.Variant(0, ua.VariantType.Int32)]

    # -- the guard around every method -----------------------------------------------------------------------
    def guarded(self, handler: Callable, method: Node) -> Callable:
        async def call(parent: ua.NodeId, *variants: ua.Variant) -> Any:
            args = tuple(v.Value if isinstance(v, ua.Variant) else v for v in variants)
            try:
                return await handler(*args)
            except MethodRefused as exc:
                name = (await method.read_browse_name()).Name
                await self._inform(f"{name} refused ({ua.StatusCode(exc.status).name}): {exc}; arguments "
                                   f"{_printable(args)}")
                results = [ua.StatusCode()] * len(args)
                if exc.argument is not None and exc.argument < len(args):
                    results[exc.argument] = ua.StatusCode(exc.argument_status)
                return ua.CallMethodResult(StatusCode=ua.StatusCode(exc.status), InputArgumentResults=results)
        return call


async def _not_implemented(*args: Any) -> None:
    raise MethodRefused(ua.StatusCodes.BadNotImplemented, "not implemented by omm3d (docs/opcua.md)")


async def _complete_definitions(server: Server, mv: int) -> None:
    """Give the Machine Vision structures that only inherit their fields (RecipeIdExternalDataType and
    RecipeIdInternalDataType: an empty ``Definition`` in the NodeSet2) their DataTypeDefinition: a client builds
    its decoders from it, and OPC 10000-3 (5.8.3) wants the inherited fields listed there. Their Python classes
    are made again from the completed definitions, so arguments of these types decode by their own encodings."""
    completed: set[Node] = set()

    async def walk(node: Node, inherited: ua.StructureDefinition | None) -> None:
        for child in await node.get_children(refs=ua.ObjectIds.HasSubtype):
            definition = await child.read_data_type_definition()
            if definition is None and inherited is not None and child.nodeid.NamespaceIndex == mv:
                encoding = (await child.get_referenced_nodes(ua.ObjectIds.HasEncoding))[0]
                for candidate in await child.get_referenced_nodes(ua.ObjectIds.HasEncoding):
                    if (await candidate.read_browse_name()).Name == "Default Binary":
                        encoding = candidate
                definition = ua.StructureDefinition(DefaultEncodingId=encoding.nodeid, BaseDataType=node.nodeid,
                                                    StructureType=inherited.StructureType,
                                                    Fields=inherited.Fields)
                await child.write_attribute(ua.AttributeIds.DataTypeDefinition,
                                            ua.DataValue(ua.Variant(definition)))
                completed.add(node)
            await walk(child, definition)
    await walk(server.get_node(ua.ObjectIds.Structure), None)
    # asyncua warns that the new classes' names are taken by their base in its ``ua`` module: known, and why
    # :meth:`OpcUaServer._type` finds them by NodeId.
    names = logging.getLogger("asyncua.ua.uatypes")
    level = names.level
    names.setLevel(logging.ERROR)
    try:
        for parent in completed:
            await load_data_type_definitions(server, parent, overwrite_existing=True)
    finally:
        names.setLevel(level)


async def _descendants(node: Node, node_class: ua.NodeClass) -> list[Node]:
    found = []
    for child in await node.get_children(refs=ua.ObjectIds.HierarchicalReferences):
        if await child.read_node_class() == node_class:
            found.append(child)
        else:
            found += await _descendants(child, node_class)
    return found


def _argument_count(args: tuple, names: tuple[str, ...]) -> None:
    if len(args) < len(names):
        raise MethodRefused(ua.StatusCodes.BadArgumentsMissing,
                            f"needs {len(names)} arguments ({', '.join(names)}), got {len(args)}")
    if len(args) > len(names):
        raise MethodRefused(ua.StatusCodes.BadTooManyArguments, f"takes {len(names)} arguments, got {len(args)}")


def _page(args: tuple, index: int) -> tuple[int, int]:
    """MaxResults (0: all) and StartIndex, the arguments ``index`` and ``index + 1``."""
    for i in (index, index + 1):
        if not isinstance(args[i] or 0, int) or (args[i] or 0) < 0:
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument, "MaxResults and StartIndex: UInt32", i,
                                ua.StatusCodes.BadTypeMismatch)
    return args[index] or 0, args[index + 1] or 0


def _cause(args: tuple) -> tuple[int, str]:
    _argument_count(args, ("Cause", "CauseDescription"))
    cause, description = args
    if not isinstance(cause, int) or not isinstance(description, (str, type(None))):
        raise MethodRefused(ua.StatusCodes.BadInvalidArgument, "Cause: Int32, CauseDescription: String",
                            0 if not isinstance(cause, int) else 1, ua.StatusCodes.BadTypeMismatch)
    return cause, description or ""


def _identifier(value: Any, names: tuple[str, ...], index: int) -> str:
    """The ``Id`` of an identifier structure, the method's argument ``index`` (of ``names``); empty if unset."""
    identifier = getattr(value, "Id", None)
    if value is None or identifier is None:
        return ""
    if not isinstance(identifier, str):
        raise MethodRefused(ua.StatusCodes.BadInvalidArgument, f"{names[index]}: Id must be a String", index,
                            ua.StatusCodes.BadTypeMismatch)
    return identifier.strip()


def _context(parameters: Any, meas_id: str) -> dict[str, Any]:
    """The run's context from StartSingleJob's Parameters (KeyValuePairs: name -> String, Int, Double or
    Boolean) and its MeasId (``meas_id``)."""
    context: dict[str, Any] = {"meas_id": meas_id} if meas_id else {}
    for i, pair in enumerate(parameters or []):
        if not isinstance(pair, ua.KeyValuePair) or not isinstance(pair.Key, ua.QualifiedName):
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument,
                                f"Parameters[{i}]: each parameter must be a KeyValuePair (name, value), got "
                                f"{type(pair).__name__}", 4, ua.StatusCodes.BadTypeMismatch)
        value = pair.Value.Value if isinstance(pair.Value, ua.Variant) else pair.Value
        if not isinstance(value, (str, int, float, bool)):
            raise MethodRefused(ua.StatusCodes.BadInvalidArgument,
                                f"Parameters[{i}] ({pair.Key.Name}): the value must be a String, an integer, a "
                                f"Double or a Boolean, got {type(value).__name__}", 4,
                                ua.StatusCodes.BadTypeMismatch)
        context[pair.Key.Name] = value
    return context


def _printable(args: tuple) -> str:
    return ", ".join(str(a)[:200] for a in args)
