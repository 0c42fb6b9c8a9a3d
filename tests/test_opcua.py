"""The OPC UA server (OPC 40100-1 Machine Vision) of a real ``omm3d serve`` on loopback, with real clients.

One server for the module (its start takes tens of seconds on a loaded 2-core machine): the head is the small
simulated one looking at the 30 µm step, its stage and light the emulated serial controllers on pseudo-terminals
(so a stage fault can be injected), its programs a 22-slice step-height program and a 301-slice one that runs long
enough to be aborted. asyncua is the client of most tests, over Basic256Sha256 Sign&Encrypt with its own
certificate; node-opcua, an independent stack, runs the same start-job/result flow (tests/opcua_node/flow.mjs).
The type nodes are compared with the official NodeSet2 XML that npm's node-opcua-nodesets ships (installed by
.ci/run), not with the copy the server loads.
"""

from __future__ import annotations

import asyncio
import hashlib
import inspect
import json
import os
import re
import shutil
import socket
import stat
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from contextlib import asynccontextmanager
from pathlib import Path

import httpx
import pytest
from asyncua import Client, Server, ua
from asyncua.crypto import cert_gen
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID
from pydantic import ValidationError

from drivers.config import OpcUaConfig
from drivers.emulation import EmulatorServer, make_emulator
from service.limits import DEFAULT_MAX_AUTH_FAILURES
from service.opcua.certs import client_trust_list, server_certificate
from service.opcua.model import HeadState, device_fault, vision_states
from tests.test_api_programs import STEP_TOML, STEP_UM
from tests.test_api_support import REPO, ServerProcess, free_port, write_config

MV = "http://opcfoundation.org/UA/MachineVision"
OWN = "urn:omm3d:head"
NODE_DIR = REPO / "tests" / "opcua_node"
OFFICIAL_XML = NODE_DIR / "node_modules" / "node-opcua-nodesets" / "nodesets" / "Opc.Ua.MachineVision.NodeSet2.xml"
SLOW_TOML = STEP_TOML.replace("z_um = {start = -6, stop = 36, step = 2}", "z_um = {start = 0, stop = 300, step = 1}")
# Waits are for a loaded 2-core machine: the step program runs in 2-5 s alone, 20 s when the box is busy.
JOB_TIMEOUT_S = 120


def _needs_node() -> None:
    """node and the npm packages are installed by .ci/run; on a machine without them these tests say so (in CI,
    where they must run, they fail)."""
    if shutil.which("node") is None or not OFFICIAL_XML.exists():
        if os.environ.get("CI"):
            pytest.fail("node or tests/opcua_node/node_modules missing: .ci/run installs them")
        pytest.skip("needs node and `npm ci --prefix tests/opcua_node` (as .ci/run does)")


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("opcua")
    stage = EmulatorServer(make_emulator("stage"), pty=True).start()
    light = EmulatorServer(make_emulator("light"), pty=True).start()
    port = free_port()
    config = write_config(tmp / "head.toml", "step", STEP_UM, stage=f'backend = "gcs"\nport = "{stage.url}"',
                          light=f'backend = "pe"\nport = "{light.url}"')
    config.write_text(config.read_text() + f"\n[opcua]\nenabled = true\nport = {port}\n", encoding="utf-8")
    programs = tmp / "data" / "programs"
    programs.mkdir(parents=True)
    (programs / "step.toml").write_text(STEP_TOML, encoding="utf-8")
    (programs / "slow.toml").write_text(SLOW_TOML, encoding="utf-8")
    server = ServerProcess(tmp / "data", config).start(timeout_s=180)
    keys = {}
    with server.http() as http:
        for role in ("viewer", "operator"):
            keys[role] = http.post("/api/v1/keys", json={"role": role, "label": f"plc {role}"}).json()["key"]
    keys["admin"] = server.key
    cert, key = _client_certificate(tmp)
    try:
        yield {"server": server, "endpoint": f"opc.tcp://127.0.0.1:{port}/omm3d", "keys": keys, "stage": stage,
               "light": light, "tmp": tmp, "cert": cert, "key": key}
    finally:
        server.stop()
        stage.stop()
        light.stop()


def _audit(http, action: str, target: str | None = None) -> dict:
    """The newest audit line of ``action`` (on ``target``): an OPC UA call leaves the line its HTTP twin does."""
    lines = [line for line in http.get("/api/v1/audit", params={"action": action}).json()["items"]
             if target is None or line["target"] == target]
    assert lines, f"no {action} audit line for {target}"
    return lines[0]


def _client_certificate(folder: Path) -> tuple[Path, Path]:
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key, "omm3d test client", {}, [x509.UniformResourceIdentifier("urn:omm3d:test-client"),
                                       x509.DNSName(socket.gethostname())],
        extended=[ExtendedKeyUsageOID.CLIENT_AUTH], days=1)
    (folder / "client-key.pem").write_bytes(cert_gen.dump_private_key_as_pem(key))
    (folder / "client-cert.der").write_bytes(cert.public_bytes(Encoding.DER))
    return folder / "client-cert.der", folder / "client-key.pem"


@asynccontextmanager
async def session(head, role: str = "operator", *, password: str | None = None):
    """An asyncua session over Basic256Sha256 Sign&Encrypt as the ``role``'s API key, with the Machine Vision
    structures loaded and the nodes the tests use."""
    client = Client(head["endpoint"], timeout=30)
    client.application_uri = "urn:omm3d:test-client"
    await client.set_security(SecurityPolicyBasic256Sha256, str(head["cert"]), str(head["key"]),
                              mode=ua.MessageSecurityMode.SignAndEncrypt)
    client.set_user(f"plc-{role}")
    client.set_password(password if password is not None else head["keys"][role])
    async with client:
        await client.load_data_type_definitions()
        mv = await client.get_namespace_index(MV)
        vision = await client.nodes.objects.get_child(f"{await client.get_namespace_index(OWN)}:VisionSystem")
        machine = await vision.get_child(f"{mv}:VisionStateMachine")
        auto = await machine.get_child(f"{mv}:AutomaticModeStateMachine")
        yield Session(client, mv, vision, machine, auto)


class Session:
    def __init__(self, client, mv, vision, machine, auto) -> None:
        self.client, self.mv, self.vision, self.machine, self.auto = client, mv, vision, machine, auto

    def type(self, type_id: int) -> type:
        """A Machine Vision structure's class by its NodeId (asyncua names subtypes after their base)."""
        return ua.get_type(ua.NodeId(type_id, self.mv))

    async def states(self) -> tuple[str, str]:
        top = await (await self.machine.get_child("0:CurrentState")).read_value()
        auto = await (await self.auto.get_child("0:CurrentState")).read_value()
        return top.Text or "", auto.Text or ""

    async def call(self, parent, name: str, *args) -> ua.CallMethodResult:
        """The raw result of a method call (asyncua's call_method raises on a bad status and drops the input
        argument results)."""
        method = await parent.get_child(f"{self.mv}:{name}")
        request = ua.CallMethodRequest(ObjectId=parent.nodeid, MethodId=method.nodeid,
                                       InputArguments=[a if isinstance(a, ua.Variant) else ua.Variant(a)
                                                       for a in args])
        (result,) = await self.client.uaclient.call([request])
        return result

    async def start(self, recipe: str = "step", part: str = "4711", product: str = "PY-30", meas: str = "m-1",
                    parameters: ua.Variant | None = None) -> ua.CallMethodResult:
        return await self.call(
            self.auto, "StartSingleJob", ua.MeasIdDataType(Id=meas), ua.PartIdDataType(Id=part),
            self.type(3002)(Id=recipe), ua.ProductIdDataType(Id=product),
            parameters if parameters is not None else ua.Variant([], ua.VariantType.ExtensionObject))

    async def start_slow(self, http: httpx.Client, part: str) -> str:
        """Start the 301-slice program; returns its job id once it has acquired two slices."""
        started = await self.start("slow", part=part)
        job_id = started.OutputArguments[0].Value.Id
        await until(lambda: http.get(f"/api/v1/jobs/{job_id}").json()["progress"]["done"] >= 2, JOB_TIMEOUT_S,
                    "the slow job to acquire")
        return job_id

    async def result(self, result_id: str) -> ua.CallMethodResult:
        management = await self.vision.get_child(f"{self.mv}:ResultManagement")
        return await self.call(management, "GetResultById", ua.ResultIdDataType(Id=result_id),
                               ua.Variant(0, ua.VariantType.Int32))

    async def cause(self, parent, name: str) -> ua.CallMethodResult:
        return await self.call(parent, name, ua.Variant(0, ua.VariantType.Int32),
                               ua.Variant("test", ua.VariantType.String))


class Recorder:
    """asyncua subscription handler: every data change and event, in order of arrival."""

    def __init__(self) -> None:
        self.changes: list[tuple[str, object]] = []
        self.events: list[object] = []
        self.names: dict = {}

    def datachange_notification(self, node, value, data) -> None:
        self.changes.append((self.names.get(node.nodeid, str(node.nodeid)), value))

    def event_notification(self, event) -> None:
        self.events.append(event)

    def results(self, job_id: str) -> list:
        return [e for e in self.events if getattr(e, "ResultId", None) is not None and e.ResultId.Id == job_id]

    def kinds(self, job_id: str) -> list[int]:
        """The event types' numbers (in the Machine Vision namespace) of ``job_id``'s events, in order."""
        return [e.EventType.Identifier for e in self.events if getattr(e, "JobId", None) is not None
                and e.JobId.Id == job_id]


async def watch(s: Session) -> tuple[Recorder, object]:
    recorder = Recorder()
    subscription = await s.client.create_subscription(50, recorder)
    auto_state = await s.auto.get_child("0:CurrentState")
    top_state = await s.machine.get_child("0:CurrentState")
    recorder.names = {auto_state.nodeid: "auto", top_state.nodeid: "top"}
    # A queue per item, so a state held for milliseconds (Preoperational during a Reset) is not overwritten by the
    # next one before it is published.
    await subscription.subscribe_data_change([auto_state, top_state], queuesize=20)
    # ResultReady, JobStarted, Ready
    await subscription.subscribe_events(s.vision, [ua.NodeId(i, s.mv) for i in (1024, 1013, 1023)])
    await asyncio.sleep(0.3)  # the initial values arrive
    return recorder, subscription


async def until(fetch, timeout_s: float, what: str, expect: object = None):
    """Poll ``fetch()`` (a value or an awaitable) until it is ``expect`` (or truthy); returns the value."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = fetch()
        if inspect.isawaitable(value):
            value = await value
        if (value == expect) if expect is not None else value:
            return value
        await asyncio.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last {value!r}")


def _job_count(head) -> int:
    with head["server"].http() as http:
        return http.get("/api/v1/jobs").json()["total"]


# -- the mapping, without a socket ------------------------------------------------------------------------------
@pytest.mark.parametrize("state,expected", [
    (HeadState(False, False, None, False), ("Preoperational", None)),
    (HeadState(True, False, None, False), ("Operational", "Ready")),
    (HeadState(True, False, None, True), ("Operational", "SingleExecution")),
    (HeadState(True, True, "stage: garbage", True), ("Halted", None)),
    (HeadState(True, False, "stage: garbage", False), ("Error", None)),
])
def test_vision_states_follow_the_service(state, expected):
    assert vision_states(state) == expected


def test_only_a_hardware_job_failing_on_a_device_is_a_fault():
    assert device_fault("failed", "hardware", "stage: no answer (command 'MOV 1 0.1')") == \
        "stage: no answer (command 'MOV 1 0.1')"
    assert device_fault("failed", "hardware", "evaluation failed: too few points") is None
    assert device_fault("failed", "offline", "camera: lost") is None
    assert device_fault("cancelled", "hardware", "stage: x") is None


def test_no_security_only_on_loopback():
    assert OpcUaConfig(security_policies=["None"]).security_policies == ["None"]
    with pytest.raises(ValidationError, match="opcua.security_policies: 'None' sends everything in clear text; "
                                              "it is allowed only on a loopback host, not on '0.0.0.0'"):
        OpcUaConfig(host="0.0.0.0", security_policies=["None", "Basic256Sha256_SignAndEncrypt"])


# -- the address space against the official NodeSet2 -----------------------------------------------------------
def _official_types() -> tuple[dict, dict]:
    """The type nodes of the official XML (NodeId -> class, browse name, supertype) and its methods' arguments."""
    ns = {"u": "http://opcfoundation.org/UA/2011/03/UANodeSet.xsd",
          "x": "http://opcfoundation.org/UA/2008/02/Types.xsd"}
    root = ET.parse(OFFICIAL_XML).getroot()
    aliases = {a.get("Alias"): a.text for a in root.find("u:Aliases", ns)}
    nodes = {n.get("NodeId"): n for n in root if n.get("NodeId")}
    types, methods = {}, {}
    for node_id, node in nodes.items():
        tag = node.tag.split("}")[1]
        refs = node.find("u:References", ns)
        if tag in ("UAObjectType", "UAVariableType", "UADataType", "UAReferenceType"):
            parent = [r.text for r in refs if r.get("ReferenceType") == "HasSubtype" and r.get("IsForward") == "false"]
            types[node_id] = (tag[2:], node.get("BrowseName").split(":")[-1], parent[0] if parent else None)
        if tag == "UAMethod" and nodes.get(node.get("ParentNodeId"), node).tag.endswith("UAObjectType"):
            arguments = {}
            for ref in refs:
                prop = nodes.get(ref.text)
                if ref.get("ReferenceType") == "HasProperty" and prop is not None:
                    arguments[prop.get("BrowseName")] = [
                        (a.find("x:Name", ns).text, aliases.get(d := a.find("x:DataType/x:Identifier", ns).text, d))
                        for a in prop.iter("{http://opcfoundation.org/UA/2008/02/Types.xsd}Argument")]
            methods[node_id] = (node.get("BrowseName").split(":")[-1], arguments)
    return types, methods


def test_the_type_nodes_are_the_official_nodeset(head):
    _needs_node()
    types, methods = _official_types()

    async def check() -> None:
        async with session(head, "viewer") as s:
            def server_id(text: str) -> ua.NodeId:  # the XML's ns=1 is the Machine Vision namespace
                node_id = ua.NodeId.from_string(text)
                return ua.NodeId(node_id.Identifier, s.mv if node_id.NamespaceIndex == 1 else 0)

            for text, (node_class, name, parent) in types.items():
                node = s.client.get_node(server_id(text))
                assert (await node.read_browse_name()) == ua.QualifiedName(name, s.mv), text
                assert (await node.read_node_class()) == getattr(ua.NodeClass, node_class), text
                supertypes = await node.get_referenced_nodes(ua.ObjectIds.HasSubtype, ua.BrowseDirection.Inverse)
                assert [n.nodeid for n in supertypes] == ([server_id(parent)] if parent else []), text
            for text, (name, arguments) in methods.items():
                method = s.client.get_node(server_id(text))
                assert (await method.read_browse_name()).Name == name, text
                for prop, expected in arguments.items():
                    value = await (await method.get_child(f"0:{prop}")).read_value()
                    assert [(a.Name, a.DataType) for a in value] == [(n, server_id(d)) for n, d in expected], \
                        f"{name}.{prop}"
            # The instance: of VisionSystemType, with the spec's components by their browse names.
            definition = await s.vision.read_type_definition()
            assert definition == ua.NodeId(1003, s.mv)
            children = {(await c.read_browse_name()).Name for c in await s.vision.get_children()}
            assert {"VisionStateMachine", "RecipeManagement", "ResultManagement", "Head"} <= children
            assert (await s.auto.read_type_definition()) == ua.NodeId(1021, s.mv)

    asyncio.run(check())


# -- the job flow ------------------------------------------------------------------------------------------------
def test_a_job_started_over_opcua_runs_and_its_result_is_fetched_by_id(head, record_property):
    server = head["server"]
    pair = ua.KeyValuePair
    parameters = ua.Variant([pair(Key=ua.QualifiedName("order"), Value=ua.Variant("A-1020")),
                             pair(Key=ua.QualifiedName("station"), Value=ua.Variant(7, ua.VariantType.Int32))],
                            ua.VariantType.ExtensionObject)

    async def flow() -> tuple[str, dict, list]:
        async with session(head, "operator") as s:
            assert await s.states() == ("Operational", "Ready")
            recorder, _ = await watch(s)
            started = await s.start(parameters=parameters)
            assert started.StatusCode.is_good(), started.StatusCode
            job_id, error = started.OutputArguments[0].Value.Id, started.OutputArguments[1].Value
            assert error == 0
            events = await until(lambda: recorder.results(job_id), JOB_TIMEOUT_S, "ResultReady")
            await until(lambda: s.states(), 10, "Ready again", ("Operational", "Ready"))
            fetched = await s.result(job_id)
            assert fetched.StatusCode.is_good(), fetched.StatusCode
            result = fetched.OutputArguments[1].Value
            assert (result.ResultId.Id, result.JobId.Id, result.ResultState, result.IsPartial) == (job_id, job_id, 1,
                                                                                                 False)
            assert (result.PartId.Id, result.ProductId.Id, result.MeasId.Id) == ("4711", "PY-30", "m-1")
            event = events[0]
            assert (event.JobId.Id, event.ResultState, event.IsPartial) == (job_id, 1, False)
            # JobStarted, ResultReady, Ready, in that order.
            await until(lambda: recorder.kinds(job_id), 10, "the Ready event", [1013, 1024, 1023])
            # The result is found by the filters it matches, and not by one it does not.
            management = await s.vision.get_child(f"{s.mv}:ResultManagement")
            empty = [ua.MeasIdDataType(Id=""), ua.PartIdDataType(Id=""), s.type(3002)(Id=""),
                     s.type(3013)(Id=""), s.type(3008)(Id=""), s.type(3008)(Id=""), ua.ProductIdDataType(Id=""),
                     ua.JobIdDataType(Id="")]

            async def listed(state: int, **ids) -> list[str]:
                arguments = list(empty)
                for index, value in ((0, ids.get("meas")), (1, ids.get("part")), (2, ids.get("recipe")),
                                     (6, ids.get("product")), (7, ids.get("job"))):
                    if value is not None:
                        arguments[index] = type(arguments[index])(Id=value)
                found = await s.call(management, "GetResultListFiltered", ua.Variant(state, ua.VariantType.Int32),
                                     *arguments, ua.Variant(0, ua.VariantType.UInt32),
                                     ua.Variant(0, ua.VariantType.UInt32), ua.Variant(0, ua.VariantType.Int32))
                assert found.StatusCode.is_good(), found.StatusCode
                return [r.JobId.Id for r in found.OutputArguments[3].Value]

            assert await listed(0, job=job_id) == [job_id]
            assert job_id in await listed(1, part="4711", recipe="step", product="PY-30", meas="m-1")
            assert await listed(4, job=job_id) == [] and await listed(0, job=job_id, part="other") == []
            states = [value.Text for name, value in recorder.changes if name == "auto"]
            return job_id, json.loads(result.ResultContent[0].Value), states

    job_id, content, states = asyncio.run(flow())
    # The AutomaticMode went through SingleExecution and back; its first value is the state at subscription.
    assert states[0] == "Ready" and "SingleExecution" in states and states[-1] == "Ready", states
    assert states.index("SingleExecution") < len(states) - 1
    # The same job over HTTP: in the queue, with what the PLC sent.
    with server.http() as http:
        job = http.get(f"/api/v1/jobs/{job_id}").json()
        assert (job["state"], job["kind"], job["verdict"]) == ("succeeded", "program", "ok")
        assert job["spec"]["serial"] == "4711" and job["spec"]["part_id"] == "PY-30"
        assert job["spec"]["context"] == {"meas_id": "m-1", "order": "A-1020", "station": 7}
        assert job_id in [j["id"] for j in http.get("/api/v1/jobs", params={"program": "step"}).json()["items"]]
        (height,) = [c for c in content["characteristics"] if c["name"] == "step.height"]
        record_property("step_height_um", height["value"])
        # The 30 µm step within the program's tolerance (±0.3 µm, the head's measured repeatability band in
        # tests/test_api_programs.py), and the verdict says so.
        assert abs(height["value"] - STEP_UM) <= 0.3 and content["verdict"] == "ok"
        # Every file the result names downloads over HTTP with the API key and has the announced hash.
        assert {"depth.x3p", "characteristics.json"} <= {f["name"] for f in content["files"]}
        for file in content["files"]:
            assert file["url"].startswith(server.url)
            body = http.get(file["url"]).content
            assert hashlib.sha256(body).hexdigest() == file["sha256"] and len(body) == file["size_bytes"]


def test_a_job_started_over_http_raises_result_ready(head):
    async def flow() -> None:
        async with session(head, "viewer") as s:
            recorder, _ = await watch(s)
            with head["server"].http() as http:
                job = http.post("/api/v1/programs/step/runs", json={"serial": "http-1"}).json()
            events = await until(lambda: recorder.results(job["id"]), JOB_TIMEOUT_S, "ResultReady")
            assert (events[0].ResultState, events[0].PartId.Id) == (1, "http-1")
            states = [value.Text for name, value in recorder.changes if name == "auto"]
            assert "SingleExecution" in states, states
            assert json.loads(events[0].ResultContent[0])["verdict"] == "ok"

    asyncio.run(flow())


def test_abort_cancels_the_running_job(head):
    async def flow() -> None:
        async with session(head, "operator") as s:
            recorder, _ = await watch(s)
            with head["server"].http() as http:
                job_id = await s.start_slow(http, "abort-1")
                assert await s.states() == ("Operational", "SingleExecution")
                aborted = await s.cause(s.auto, "Abort")
                assert aborted.StatusCode.is_good() and aborted.OutputArguments[0].Value == 0
                events = await until(lambda: recorder.results(job_id), JOB_TIMEOUT_S, "ResultReady")
                assert events[0].ResultState == 3  # aborted
                assert http.get(f"/api/v1/jobs/{job_id}").json()["state"] == "cancelled"
                line = _audit(http, "job.cancelled", job_id)
                assert line["actor_label"] == "plc operator"
                assert line["detail"] == "OPC UA Abort: asked to stop while running"
            await until(lambda: s.states(), 10, "Ready after Abort", ("Operational", "Ready"))
            again = await s.cause(s.auto, "Abort")
            assert again.StatusCode.value == ua.StatusCodes.BadInvalidState  # nothing left to abort

    asyncio.run(flow())


def test_bad_calls_answer_the_spec_codes_and_start_nothing(head):
    async def flow() -> None:
        before = _job_count(head)
        async with session(head, "operator") as s:
            recorder = Recorder()
            subscription = await s.client.create_subscription(50, recorder)
            await subscription.subscribe_events(s.vision, ua.NodeId(1037, s.mv))  # VisionDiagnosticInfoEventType
            unknown = await s.start("no-such-program")
            assert unknown.StatusCode.value == ua.StatusCodes.BadInvalidArgument
            assert [r.value for r in unknown.InputArgumentResults] == [0, 0, ua.StatusCodes.BadNotFound, 0, 0]
            malformed = await s.start(parameters=ua.Variant(["order=A-1"], ua.VariantType.String))
            assert malformed.StatusCode.value == ua.StatusCodes.BadInvalidArgument
            assert malformed.InputArgumentResults[4].value == ua.StatusCodes.BadTypeMismatch
            no_part = await s.start(part="")
            assert no_part.StatusCode.value == ua.StatusCodes.BadInvalidArgument
            assert no_part.InputArgumentResults[1].value == ua.StatusCodes.BadInvalidArgument
            too_few = await s.call(s.auto, "StartSingleJob", ua.MeasIdDataType(Id="m"))
            assert too_few.StatusCode.value == ua.StatusCodes.BadArgumentsMissing
            assert (await s.cause(s.auto, "Stop")).StatusCode.value == ua.StatusCodes.BadInvalidState  # Ready
            await until(lambda: len(recorder.events) >= 5, 10, "the diagnostic events")
            assert "RecipeId: no program 'no-such-program'" in recorder.events[0].Message.Text
            assert _job_count(head) == before
            # Busy: one job runs, a second start is refused and queues nothing.
            slow = await s.start("slow", part="busy-1")
            assert slow.StatusCode.is_good()
            busy = await s.start()
            assert busy.StatusCode.value == ua.StatusCodes.BadInvalidState
            assert _job_count(head) == before + 1
            assert (await s.cause(s.auto, "Abort")).StatusCode.is_good()
            await until(lambda: s.states(), JOB_TIMEOUT_S, "Ready after Abort", ("Operational", "Ready"))
            # Nothing is a client's to write: not the state a PLC relies on, not a live variable.
            state = await s.auto.get_child("0:CurrentState")
            with pytest.raises(ua.UaStatusCodeError) as denied:
                await state.write_value(ua.LocalizedText("Ready"))
            assert denied.value.code == ua.StatusCodes.BadUserAccessDenied
        async with session(head, "viewer") as viewer:
            refused = await viewer.start()
            assert refused.StatusCode.value == ua.StatusCodes.BadUserAccessDenied
            assert (await viewer.cause(viewer.machine, "Halt")).StatusCode.value == ua.StatusCodes.BadUserAccessDenied
            assert (await viewer.result("j_000000000000")).StatusCode.value == ua.StatusCodes.BadInvalidArgument
        assert _job_count(head) == before + 1

    asyncio.run(flow())


def test_sessions_need_a_valid_key_and_the_key_file_is_private(head):
    async def refused(password: str) -> None:
        with pytest.raises(ua.UaStatusCodeError) as error:
            async with session(head, "viewer", password=password):
                pass
        assert error.value.code in (ua.StatusCodes.BadUserAccessDenied, ua.StatusCodes.BadIdentityTokenRejected)

    async def anonymous() -> None:
        client = Client(head["endpoint"], timeout=30)
        client.application_uri = "urn:omm3d:test-client"
        await client.set_security(SecurityPolicyBasic256Sha256, str(head["cert"]), str(head["key"]))
        with pytest.raises(ua.UaStatusCodeError):
            async with client:
                pass
        endpoints = await Client(head["endpoint"], timeout=30).connect_and_get_server_endpoints()
        assert {(e.SecurityPolicyUri.rsplit("#", 1)[1], e.SecurityMode) for e in endpoints} == {
            ("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt)}
        assert {t.TokenType for e in endpoints for t in e.UserIdentityTokens} == {ua.UserTokenType.UserName}

    asyncio.run(refused("omm3d_00000000_not-a-key"))
    asyncio.run(refused(""))
    asyncio.run(anonymous())
    folder = head["server"].data_dir / "opcua"
    assert stat.S_IMODE((folder / "server-key.pem").stat().st_mode) == 0o600
    certificate = x509.load_der_x509_certificate((folder / "server-cert.der").read_bytes())
    uris = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "urn:omm3d:test-head" in uris.get_values_for_type(x509.UniformResourceIdentifier)


def test_failed_logins_are_throttled_per_client_certificate(head, tmp_path):
    """After the HTTP throttle's number of failed logins from one client certificate, even the right key is
    refused from it (for the throttle's window); a client with another certificate is not held up."""
    cert, key = _client_certificate(tmp_path)
    guesser = {**head, "cert": cert, "key": key}

    async def refused(password: str | None = None) -> None:
        with pytest.raises(ua.UaStatusCodeError) as error:
            async with session(guesser, "viewer", password=password):
                pass
        assert error.value.code == ua.StatusCodes.BadUserAccessDenied

    async def flow() -> None:
        for attempt in range(DEFAULT_MAX_AUTH_FAILURES):
            await refused(f"omm3d_00000000_guess-{attempt}")
        await refused()  # the viewer's valid key, from the throttled certificate
        async with session(head, "viewer") as s:
            assert await s.states() == ("Operational", "Ready")

    asyncio.run(flow())


def test_a_trust_list_admits_only_the_client_certificates_in_it(tmp_path):
    """`client_certificates = "trusted"`: asyncua's own server with the service's validator, real clients. A
    certificate in trusted/ opens a session; another is refused and kept in rejected/; moved to trusted/ it is
    admitted without a restart."""
    trusted, stranger = tmp_path / "trusted-client", tmp_path / "stranger"
    trusted.mkdir(), stranger.mkdir()
    certs = {"trusted": _client_certificate(trusted), "stranger": _client_certificate(stranger)}
    pki = tmp_path / "data" / "opcua"

    async def connect(endpoint: str, who: str) -> None:
        client = Client(endpoint, timeout=10)
        client.application_uri = "urn:omm3d:test-client"
        await client.set_security(SecurityPolicyBasic256Sha256, *map(str, certs[who]),
                                  mode=ua.MessageSecurityMode.SignAndEncrypt)
        async with client:
            await client.nodes.server_state.read_value()

    async def flow() -> None:
        server = Server()
        await server.init()
        endpoint = f"opc.tcp://127.0.0.1:{free_port()}/trust"
        server.set_endpoint(endpoint)
        await server.set_application_uri("urn:omm3d:trust-test")
        cert, key = server_certificate(tmp_path / "data", "urn:omm3d:trust-test")
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        server.set_certificate_validator(await client_trust_list(tmp_path / "data"))
        shutil.copy(certs["trusted"][0], pki / "trusted" / "plc.der")
        async with server:
            await connect(endpoint, "trusted")
            with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
                await connect(endpoint, "stranger")
            thumbprint = x509.load_der_x509_certificate(certs["stranger"][0].read_bytes()).fingerprint(
                hashes.SHA1()).hex()
            (rejected,) = (pki / "rejected").iterdir()
            assert rejected.name == f"{thumbprint}.der"
            rejected.rename(pki / "trusted" / rejected.name)
            await connect(endpoint, "stranger")
            assert list((pki / "rejected").iterdir()) == []

    asyncio.run(flow())


def test_node_opcua_runs_the_same_flow(head):
    _needs_node()
    proc = subprocess.run(["node", str(NODE_DIR / "flow.mjs"), head["endpoint"], head["keys"]["operator"], "step",
                           "node-4711", str(head["tmp"] / "node-pki")],
                          capture_output=True, text=True, timeout=JOB_TIMEOUT_S + 60, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # node-opcua logs its warnings to stdout too; the flow's answer is its one JSON line.
    (line,) = [line for line in proc.stdout.splitlines() if line.startswith('{"job"')]
    out = json.loads(line)
    assert out["error"] == 0 and out["event"]["jobId"] == out["job"] == out["event"]["resultId"]
    assert (out["event"]["resultState"], out["event"]["isPartial"]) == (1, False)
    assert (out["result"]["resultState"], out["result"]["partId"]) == (1, "node-4711")
    assert "SingleExecution" in out["states"] and out["states"][-1] == "Ready", out["states"]
    content = json.loads(out["result"]["content"][0])
    assert content["verdict"] == "ok"
    with head["server"].http() as http:
        job = http.get(f"/api/v1/jobs/{out['job']}").json()
    assert (job["state"], job["spec"]["serial"], job["spec"]["context"]) == ("succeeded", "node-4711",
                                                                           {"meas_id": "node-meas-1"})


def test_the_configuration_in_the_docs_is_valid():
    text = (REPO / "docs" / "opcua.md").read_text(encoding="utf-8")
    block = text.split("```toml\n[opcua]\n", 1)[1].split("```", 1)[0]
    config = OpcUaConfig.model_validate(tomllib.loads(block))
    assert (config.host, config.client_certificates) == ("0.0.0.0", "trusted")


def test_the_python_client_in_the_docs_runs(head, tmp_path):
    text = (REPO / "docs" / "opcua.md").read_text(encoding="utf-8")
    code = text.split("## A client in Python", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    env = {**os.environ, "OMM3D_OPCUA_URL": head["endpoint"], "OMM3D_API_KEY": head["keys"]["operator"],
           "OMM3D_PROGRAM": "step"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path,
                          timeout=JOB_TIMEOUT_S + 60)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert re.fullmatch(r"job j_[0-9a-f]{12}: result state 1, verdict ok", lines[0]), lines
    (height,) = [float(line.split()[2]) for line in lines if line.startswith("  step.height = ")]
    assert abs(height - STEP_UM) <= 0.3  # the program's tolerance, as in the flow test above
    assert any(line.startswith("  depth.x3p: http://127.0.0.1:") for line in lines)


# -- stops and faults (last: they change the head) -------------------------------------------------------------
def test_halt_and_the_http_stop_halt_the_head_and_reset_makes_it_ready(head):
    async def flow() -> None:
        async with session(head, "operator") as s:
            halted = await s.cause(s.machine, "Halt")
            assert halted.StatusCode.is_good()
            await until(lambda: s.states(), 10, "Halted", ("Halted", ""))
            with head["server"].http() as http:
                assert http.get("/api/v1/instrument").json()["emergency_stopped"]
                assert (await s.start()).StatusCode.value == ua.StatusCodes.BadInvalidState  # not ready
                assert (await s.cause(s.machine, "Reset")).StatusCode.is_good()
                assert await s.states() == ("Operational", "Ready")
                assert not http.get("/api/v1/instrument").json()["emergency_stopped"]
                stopped, reset = _audit(http, "instrument.stopped"), _audit(http, "instrument.reset")
                assert (stopped["actor_label"], reset["actor_label"]) == ("plc operator", "plc operator")
                assert stopped["detail"].startswith("OPC UA Halt by ") and reset["detail"] == "OPC UA Reset"
                http.post("/api/v1/instrument/stop", json={"reason": "door opened"})
                await until(lambda: s.states(), 10, "Halted by the HTTP stop", ("Halted", ""))
                http.post("/api/v1/instrument/reset")
            await until(lambda: s.states(), 10, "Ready after the HTTP reset", ("Operational", "Ready"))

    asyncio.run(flow())


def test_a_stage_fault_shows_error_until_reset(head):
    stage = head["stage"]

    async def flow() -> None:
        async with session(head, "operator") as s:
            recorder, _ = await watch(s)
            with head["server"].http() as http:
                job_id = await s.start_slow(http, "fault-1")
                stage.faults.garbage = True
                events = await until(lambda: recorder.results(job_id), JOB_TIMEOUT_S, "ResultReady")
                stage.faults.clear()
                assert events[0].ResultState == 4  # failed
                job = http.get(f"/api/v1/jobs/{job_id}").json()
                assert job["state"] == "failed" and job["error"].startswith("stage: ")
            await until(lambda: s.states(), 10, "Error", ("Error", ""))
            assert (await s.start()).StatusCode.value == ua.StatusCodes.BadInvalidState
            reset = await s.cause(s.machine, "Reset")
            assert reset.StatusCode.is_good()
            await until(lambda: s.states(), 10, "Operational after Reset", ("Operational", "Ready"))
            tops = await until(lambda: [v.Text for name, v in recorder.changes if name == "top"][-3:], 10,
                               "the state changes to be published", ["Error", "Preoperational", "Operational"])
            assert tops == ["Error", "Preoperational", "Operational"]

    asyncio.run(flow())
