// Check an MCAP file's transform tree with Foxglove's own TypeScript reader (@mcap/core): every message's
// frame_id must resolve to `map` at its log time, through /tf_static and /tf (a /tf parent given at or
// before it). Protobuf messages are decoded with protobufjs from the file's own schema (FileDescriptorSet).
//
//   npm ci --prefix tools/scene_check_node
//   node tools/scene_check_node/check.mjs drive.mcap [scored.mcap ...]
//
// Prints one line per topic whose frames do not resolve, and exits 1 when there is any.
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import { open } from "node:fs/promises";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const ROOT = "map";

function decoderOf(schema) {
  if (schema.encoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(schema.data);
    const type = protobuf.Root.fromDescriptor(set).lookupType(schema.name);
    return (data) => type.toObject(type.decode(data), { longs: Number, defaults: true });
  }
  if (schema.encoding === "jsonschema") {
    const text = new TextDecoder();
    return (data) => JSON.parse(text.decode(data));
  }
  return null;
}

function stampNs(t) {
  return BigInt(t?.seconds ?? 0) * 1_000_000_000n + BigInt(t?.nanos ?? 0);
}

async function check(path) {
  const handle = await open(path, "r");
  const reader = await McapIndexedReader.Initialize({
    readable: new FileHandleReadable(handle),
    decompressHandlers: await loadDecompressHandlers(),
  });
  const decoders = new Map();
  for (const [id, channel] of reader.channelsById) {
    const schema = reader.schemasById.get(channel.schemaId);
    decoders.set(id, { topic: channel.topic, schema: schema?.name, decode: schema ? decoderOf(schema) : null });
  }
  const stat = new Map(); // child -> parent
  const dyn = new Map(); // child -> {parent, first log time}
  const bad = new Map();
  let count = 0;
  const resolves = (frame, t) => {
    for (let i = 0; i < 64; i++) {
      if (frame === ROOT) return true;
      if (stat.has(frame)) frame = stat.get(frame);
      else if (dyn.has(frame) && dyn.get(frame).first <= t) frame = dyn.get(frame).parent;
      else return false;
    }
    return false;
  };
  const pending = [];
  for await (const msg of reader.readMessages()) {
    const d = decoders.get(msg.channelId);
    if (!d?.decode) continue;
    const value = d.decode(msg.data);
    count++;
    let frame = value.frame_id ?? value.frameId;
    if (d.schema === "foxglove.FrameTransform") {
      const child = value.child_frame_id ?? value.childFrameId;
      const parent = value.parent_frame_id ?? value.parentFrameId;
      if (d.topic === "/tf_static") {
        stat.set(child, parent);
        pending.push(child);
        continue;
      }
      if (!dyn.has(child)) dyn.set(child, { parent, first: stampNs(value.timestamp) });
      frame = parent;
    }
    if (!frame) continue;
    if (!resolves(frame, msg.logTime)) {
      const b = bad.get(d.topic) ?? { frame, first: msg.logTime, n: 0 };
      b.n++;
      bad.set(d.topic, b);
    }
  }
  for (const child of pending) {
    if (!resolves(child, 2n ** 63n)) bad.set("/tf_static", { frame: child, first: 0n, n: 1 });
  }
  await handle.close();
  const lines = [...bad].map(([topic, b]) =>
    `${path}: ${topic}: ${b.n} message(s) whose frame '${b.frame}' does not resolve to ${ROOT} (the first at ${b.first} ns)`);
  return { lines, count };
}

let failed = false;
for (const path of process.argv.slice(2)) {
  const { lines, count } = await check(path);
  for (const line of lines) console.error(line);
  if (lines.length) failed = true;
  else console.log(`${path}: ${count} messages, every frame_id resolves to ${ROOT} (@mcap/core)`);
}
process.exit(failed ? 1 : 0);
