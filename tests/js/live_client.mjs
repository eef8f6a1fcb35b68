// A Foxglove WebSocket client (@foxglove/ws-protocol, subprotocol foxglove.sdk.v1, as the
// Foxglove app asks foxglove-sdk's server) that subscribes to every channel and reports.
//
//   node live_client.mjs ws://127.0.0.1:PORT SCENES [TIMEOUT_S]
//
// Connects (retrying until TIMEOUT_S), subscribes to every advertised channel, and stops once
// SCENES foxglove.SceneUpdate messages arrived (each validated against @foxglove/schemas'
// SceneUpdate with ajv) or at TIMEOUT_S. Prints one JSON report; exit 0 iff SCENES valid ones came.
import wsProtocol from "@foxglove/ws-protocol";
import Ajv from "ajv";
import WebSocket from "ws";
import foxglove from "@foxglove/schemas/jsonschema.js";

const { FoxgloveClient } = wsProtocol;

const [url, wantArg, timeoutArg] = process.argv.slice(2);
const want = Number(wantArg ?? 5);
const deadline = Date.now() + 1000 * Number(timeoutArg ?? 30);
const validate = new Ajv({ strict: false }).compile(foxglove.SceneUpdate);
const report = { url, channels: {}, messages: {}, scenes: 0, invalid: 0, errors: [], robots_seen: 0 };
const bySubscription = new Map();

function finish() {
  process.stdout.write(JSON.stringify(report) + "\n");
  process.exit(report.scenes >= want && report.invalid === 0 ? 0 : 1);
}

function connect() {
  const ws = new WebSocket(url, ["foxglove.sdk.v1"]);
  const client = new FoxgloveClient({ ws });
  client.on("error", (e) => {
    if (Date.now() > deadline) { report.errors.push(String(e?.message ?? e)); finish(); }
  });
  client.on("close", () => {
    if (report.scenes >= want) return;
    if (Date.now() > deadline) finish();
    else setTimeout(connect, 200); // the server may not listen yet
  });
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      report.channels[ch.topic] = ch.schemaName;
      bySubscription.set(client.subscribe(ch.id), ch);
    }
  });
  client.on("message", ({ subscriptionId, data }) => {
    const ch = bySubscription.get(subscriptionId);
    if (!ch) return;
    report.messages[ch.topic] = (report.messages[ch.topic] ?? 0) + 1;
    if (ch.schemaName !== "foxglove.SceneUpdate") return;
    const doc = JSON.parse(new TextDecoder().decode(data));
    if (!validate(doc)) {
      report.invalid += 1;
      if (report.errors.length < 5) report.errors.push(JSON.stringify(validate.errors).slice(0, 400));
      return;
    }
    const robots = doc.entities.find((e) => e.id === "robots");
    report.robots_seen = Math.max(report.robots_seen, robots ? robots.arrows.length : 0);
    report.scenes += 1;
    if (report.scenes >= want) { client.close(); finish(); }
  });
}

setTimeout(() => finish(), Math.max(0, deadline - Date.now()) + 100);
connect();
