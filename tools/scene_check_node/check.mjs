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
import { decoderOf, FrameTree, ROOT } from "./frame_tree.mjs";

async function check(path) {
  const handle = await open(path, "r");
  const reader = await McapIndexedReader.Initialize({
    readable: new FileHandleReadable(handle),
    decompressHandlers: await loadDecompressHandlers(),
  });
  const decoders = new Map();
  for (const [id, channel] of reader.channelsById) {
    const schema = reader.schemasById.get(channel.schemaId);
    const decode = schema ? decoderOf(schema.encoding, schema.name, schema.data) : null;
    decoders.set(id, { topic: channel.topic, schema: schema?.name, decode });
  }
  const tree = new FrameTree();
  for await (const msg of reader.readMessages()) {
    const d = decoders.get(msg.channelId);
    if (d?.decode) tree.observe(d.topic, d.schema, d.decode(msg.data), msg.logTime);
  }
  await handle.close();
  return { lines: tree.problems(path), count: tree.count };
}

let failed = false;
for (const path of process.argv.slice(2)) {
  const { lines, count } = await check(path);
  for (const line of lines) console.error(line);
  if (lines.length) failed = true;
  else console.log(`${path}: ${count} messages, every frame_id resolves to ${ROOT} (@mcap/core)`);
}
process.exit(failed ? 1 : 0);
