// Reads an MCAP file the way Foxglove does and checks it against Foxglove's own schemas.
//
//   node check_mcap.mjs RUN.mcap            -> one JSON report on stdout; exit 0 iff no errors
//   node check_mcap.mjs --scene-schema      -> the official foxglove.SceneUpdate JSON Schema
//
// Checks: @mcap/core's indexed reader and stream reader both read every message (chunk CRCs
// checked), they agree on the count, the data-section CRC in DataEnd is the CRC-32 of the data
// section, every channel's log times never decrease, every `foxglove.*` message validates against
// @foxglove/schemas' schema of that name (and the schema recorded equals it), every other
// message against the JSON Schema of its channel.
import { readFileSync } from "node:fs";
import { crc32 } from "node:zlib";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import Ajv from "ajv";
import { decompress } from "fzstd";
import foxglove from "@foxglove/schemas/jsonschema.js";

const MAX_ERRORS = 20;
const decompressHandlers = {
  zstd: (data, size) => decompress(data, new Uint8Array(Number(size))),
};
const isEqual = (a, b) => JSON.stringify(sortKeys(a)) === JSON.stringify(sortKeys(b));
function sortKeys(v) {
  if (Array.isArray(v)) return v.map(sortKeys);
  if (v && typeof v === "object") return Object.fromEntries(Object.keys(v).sort().map((k) => [k, sortKeys(v[k])]));
  return v;
}

async function indexedMessages(bytes) {
  const readable = {
    size: async () => BigInt(bytes.byteLength),
    read: async (offset, length) => bytes.subarray(Number(offset), Number(offset + length)),
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const out = [];
  for await (const m of reader.readMessages({ validateCrcs: true })) out.push(m);
  return { reader, messages: out };
}

function streamRecords(bytes) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(bytes);
  const records = [];
  for (let r; (r = reader.nextRecord()); ) records.push(r);
  if (!reader.done()) throw new Error("stream reader: file does not end with a footer and magic");
  return records;
}

async function check(path) {
  const bytes = new Uint8Array(readFileSync(path));
  const errors = [];
  const err = (msg) => errors.length < MAX_ERRORS && errors.push(msg);
  const { reader, messages: indexed } = await indexedMessages(bytes);
  const records = streamRecords(bytes);
  const streamed = records.filter((r) => r.type === "Message");
  if (indexed.length !== streamed.length) err(`indexed reader read ${indexed.length} messages, stream reader ${streamed.length}`);

  // Data section: from the start of the file up to the DataEnd record, just before the summary.
  const dataEnd = records.find((r) => r.type === "DataEnd");
  const dataEndAt = Number(reader.footer.summaryStart) - 13; // opcode 1 + length 8 + crc 4
  const crc = crc32(bytes.subarray(0, dataEndAt));
  if (!dataEnd || dataEnd.dataSectionCrc !== crc) err(`data section CRC: DataEnd says ${dataEnd?.dataSectionCrc}, CRC-32 of the data section is ${crc}`);

  const ajv = new Ajv({ strict: false, allErrors: false });
  const schemas = new Map(records.filter((r) => r.type === "Schema").map((s) => [s.id, s]));
  const validators = new Map();
  const topics = new Map();
  for (const ch of records.filter((r) => r.type === "Channel")) {
    if (topics.has(ch.id)) continue; // the summary section repeats every channel
    const s = schemas.get(ch.schemaId);
    const recorded = JSON.parse(new TextDecoder().decode(s.data));
    let schema = recorded;
    if (s.name.startsWith("foxglove.")) {
      schema = foxglove[s.name.slice("foxglove.".length)];
      if (!schema) err(`${ch.topic}: ${s.name} is not a schema of @foxglove/schemas`);
      else if (!isEqual(schema, recorded)) err(`${ch.topic}: the recorded ${s.name} schema differs from @foxglove/schemas'`);
    }
    if (ch.messageEncoding !== "json" || s.encoding !== "jsonschema") err(`${ch.topic}: encoding ${ch.messageEncoding}/${s.encoding}, expected json/jsonschema`);
    validators.set(ch.id, ajv.compile(schema ?? {}));
    topics.set(ch.id, { topic: ch.topic, schema: s.name, messages: 0, invalid: 0, decreases: 0, last: 0n });
  }
  for (const m of streamed) {
    const t = topics.get(m.channelId);
    t.messages += 1;
    if (m.logTime < t.last) t.decreases += 1;
    t.last = m.logTime;
    const validate = validators.get(m.channelId);
    if (!validate(JSON.parse(new TextDecoder().decode(m.data)))) {
      t.invalid += 1;
      if (t.invalid <= 2) err(`${t.topic} (${t.schema}) message ${t.messages}: ${ajv.errorsText(validate.errors)}`);
    }
  }
  const channels = [...topics.values()].map(({ last, ...rest }) => rest);
  for (const c of channels) if (c.decreases) err(`${c.topic}: log time decreases ${c.decreases} times in file order`);
  return { path, messages: streamed.length, indexed: indexed.length, data_section_crc: dataEnd?.dataSectionCrc ?? null, channels, errors };
}

if (process.argv[2] === "--scene-schema") {
  process.stdout.write(JSON.stringify(foxglove.SceneUpdate, null, 2) + "\n");
} else {
  const report = await check(process.argv[2]);
  process.stdout.write(JSON.stringify(report) + "\n");
  process.exit(report.errors.length ? 1 : 0);
}
