// A PLC-style client on an independent OPC UA stack (node-opcua): start a job on omm3d's VisionSystem, wait for its
// ResultReady event, fetch the result by id. tests/test_opcua.py runs it and checks what it prints.
//
//   node tests/opcua_node/flow.mjs ENDPOINT API_KEY RECIPE PART_ID PKI_DIR
//
// Prints one JSON object: the job id, the AutomaticMode states seen, the ResultReady event's fields and the
// result's state and content. Exits non-zero with the reason on any failure.
import {
    AttributeIds, ClientMonitoredItem, ClientSubscription, DataType, MessageSecurityMode, OPCUAClient,
    SecurityPolicy, TimestampsToReturn, UserTokenType, VariantArrayType, coerceNodeId, constructEventFilter, makeBrowsePath,
} from "node-opcua-client";
import { OPCUACertificateManager } from "node-opcua-certificate-manager";

const [endpoint, key, recipe, partId, pkiDir] = process.argv.slice(2);
const MV = "http://opcfoundation.org/UA/MachineVision";
const OWN = "urn:omm3d:head";
const TIMEOUT_MS = 120000;

function fail(message) {
    console.error(`flow.mjs: ${message}`);
    process.exit(1);
}

const deadline = setTimeout(() => fail(`no result within ${TIMEOUT_MS} ms`), TIMEOUT_MS);
const certificateManager = new OPCUACertificateManager({ rootFolder: pkiDir, automaticallyAcceptUnknownCertificate: true });
const client = OPCUAClient.create({
    applicationName: "omm3d-interop-test", endpointMustExist: false, connectionStrategy: { maxRetry: 2 },
    securityMode: MessageSecurityMode.SignAndEncrypt, securityPolicy: SecurityPolicy.Basic256Sha256,
    clientCertificateManager: certificateManager,
});

await client.connect(endpoint);
const session = await client.createSession({ type: UserTokenType.UserName, userName: "node-plc", password: key });
const namespaces = (await session.read({ nodeId: "i=2255", attributeId: AttributeIds.Value })).value.value;
const mv = namespaces.indexOf(MV);
const own = namespaces.indexOf(OWN);
if (mv < 0 || own < 0) fail(`namespaces ${MV} and ${OWN} expected, server has ${namespaces}`);

async function resolve(path) {
    const result = await session.translateBrowsePath(makeBrowsePath("i=85", path));
    if (!result.statusCode.isGood()) fail(`browse path ${path}: ${result.statusCode.toString()}`);
    return result.targets[0].targetId;
}
const vision = await resolve(`/${own}:VisionSystem`);
const auto = await resolve(`/${own}:VisionSystem/${mv}:VisionStateMachine/${mv}:AutomaticModeStateMachine`);
const autoState = await resolve(`/${own}:VisionSystem/${mv}:VisionStateMachine/${mv}:AutomaticModeStateMachine/CurrentState`);
const start = await resolve(`/${own}:VisionSystem/${mv}:VisionStateMachine/${mv}:AutomaticModeStateMachine/${mv}:StartSingleJob`);
const results = await resolve(`/${own}:VisionSystem/${mv}:ResultManagement`);
const getResult = await resolve(`/${own}:VisionSystem/${mv}:ResultManagement/${mv}:GetResultById`);

const states = [];
const subscription = ClientSubscription.create(session, {
    requestedPublishingInterval: 100, requestedMaxKeepAliveCount: 20, publishingEnabled: true,
});
const watched = ClientMonitoredItem.create(subscription, { nodeId: autoState, attributeId: AttributeIds.Value },
    { samplingInterval: 50, queueSize: 100, discardOldest: false }, TimestampsToReturn.Both);
watched.on("changed", (value) => states.push(value.value.value.text));
const fields = ["EventType", "Message", `${mv}:ResultId`, `${mv}:JobId`, `${mv}:ResultState`, `${mv}:IsPartial`];
const events = ClientMonitoredItem.create(subscription, { nodeId: vision, attributeId: AttributeIds.EventNotifier },
    { queueSize: 100, filter: constructEventFilter(fields) }, TimestampsToReturn.Both);
let resolveResult;
const resultEvent = new Promise((resolve) => { resolveResult = resolve; });
events.on("changed", (values) => {
    const event = Object.fromEntries(fields.map((name, i) => [name.split(":").pop(), values[i].value]));
    if (event.EventType.toString() === `ns=${mv};i=1024`) resolveResult(event);  // ResultReadyEventType
});
await new Promise((resolve) => setTimeout(resolve, 500));  // the monitored items are created and sampled

// The Machine Vision structures by their NodeIds in the official NodeSet2 (OPC 40100-1).
const TYPES = { MeasIdDataType: 3015, PartIdDataType: 3004, RecipeIdExternalDataType: 3002, ProductIdDataType: 3003,
                ResultIdDataType: 3021 };
const id = async (typeName, pojo) => ({
    dataType: DataType.ExtensionObject,
    value: await session.constructExtensionObject(coerceNodeId(`ns=${mv};i=${TYPES[typeName]}`), pojo),
});
const call = await session.call({
    objectId: auto, methodId: start, inputArguments: [
        await id("MeasIdDataType", { id: "node-meas-1" }), await id("PartIdDataType", { id: partId }),
        await id("RecipeIdExternalDataType", { id: recipe }),
        await id("ProductIdDataType", { id: "" }),
        { dataType: DataType.Variant, arrayType: VariantArrayType.Array, value: [] },
    ],
});
if (!call.statusCode.isGood()) fail(`StartSingleJob: ${call.statusCode.toString()}`);
const jobId = call.outputArguments[0].value.id;

let event = await resultEvent;
while (event.JobId.id !== jobId) {
    event = await new Promise((resolve) => { resolveResult = resolve; });
}
const fetched = await session.call({
    objectId: results, methodId: getResult, inputArguments: [
        await id("ResultIdDataType", { id: event.ResultId.id }), { dataType: DataType.Int32, value: 0 },
    ],
});
if (!fetched.statusCode.isGood()) fail(`GetResultById: ${fetched.statusCode.toString()}`);
const result = fetched.outputArguments[1].value;
await new Promise((resolve) => setTimeout(resolve, 500));  // the last state change is published
clearTimeout(deadline);
console.log(JSON.stringify({
    job: jobId, error: call.outputArguments[1].value, states,
    event: { resultId: event.ResultId.id, jobId: event.JobId.id, resultState: event.ResultState,
             isPartial: event.IsPartial, message: event.Message.text },
    result: { resultState: result.resultState, jobId: result.jobId.id, partId: result.partId.id,
              content: result.resultContent.map((v) => v.value) },
}));
await subscription.terminate();
await session.close();
await client.disconnect();
