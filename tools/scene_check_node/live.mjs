// Check the live view's transform tree with Foxglove's own WebSocket client (@foxglove/ws-protocol): subscribe
// to every channel `unloc view` advertises and check that every message's frame_id resolves to `map` at its
// log time through the /tf_static and /tf messages received (the same tree as check.mjs).
//
//   npm ci --prefix tools/scene_check_node
//   unloc view --port 8765 &
//   node tools/scene_check_node/live.mjs ws://127.0.0.1:8765 [--idle 2] [--timeout 60] &
//   unloc replay drive.mcap      (and `unloc localize --model m.pt` beside it for the estimates)
//
// It stops once no message with a frame came for --idle seconds (after the first; a worker's status, which has
// none, ticks on), at --timeout, or on SIGINT/SIGTERM. It prints one line per topic whose frames do not resolve
// on stderr, the /tf links and the count of messages on stdout, and exits 1 when a topic does not resolve
// (2: no message came).
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";
import { decoderOf, FrameTree, ROOT } from "./frame_tree.mjs";

const { FoxgloveClient } = wsProtocol; // a CommonJS package

function options(argv) {
  const opts = { url: null, idle: 2, timeout: 60 };
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    if (a === "--idle" || a === "--timeout") {
      const v = Number(argv[++i]);
      if (!(v > 0)) throw new Error(`${a} ${argv[i]}: not a positive number of seconds`);
      opts[a.slice(2)] = v;
    } else if (a === "--help" || a === "-h") {
      console.log("usage: node live.mjs ws://HOST:PORT [--idle S] [--timeout S]");
      process.exit(0);
    } else if (!opts.url && /^wss?:\/\//.test(a)) opts.url = a;
    else throw new Error(`${a}: expected ws://HOST:PORT, --idle S or --timeout S`);
  }
  if (!opts.url) throw new Error("no ws://HOST:PORT given");
  return opts;
}

function schemaBytes(channel) {
  if (channel.schemaEncoding === "protobuf" || channel.schemaEncoding === "flatbuffer") {
    return Buffer.from(channel.schema, "base64");
  }
  return new TextEncoder().encode(channel.schema);
}

let opts;
try {
  opts = options(process.argv.slice(2));
} catch (err) {
  console.error(`live.mjs: ${err.message}`);
  process.exit(2);
}

const tree = new FrameTree();
const subs = new Map(); // subscription id -> {topic, schema, decode}
const undecodable = new Map(); // topic -> reason
let lastMessage = 0;
let channels = 0;
const client = new FoxgloveClient({ ws: new WebSocket(opts.url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]) });

let finished = false;
function finish(reason) {
  if (finished) return;
  finished = true;
  client.close();
  const lines = tree.problems(opts.url);
  for (const [topic, why] of undecodable) lines.push(`${opts.url}: ${topic}: not decoded (${why})`);
  for (const line of lines) console.error(line);
  if (!tree.count) {
    console.error(`${opts.url}: no message received (${reason})`);
    process.exit(2);
  }
  const links = [...tree.dynamic].map(([child, link]) => `${link.parent} -> ${child}`).sort();
  console.log(`${opts.url}: /tf links: ${links.join(", ") || "none"}`);
  const verdict = lines.length ? `${lines.length} topic(s) do not resolve` : `every frame_id resolves to ${ROOT}`;
  console.log(`${opts.url}: ${tree.count} messages on ${channels} channels, ${verdict} (@foxglove/ws-protocol; ` +
    `${reason})`);
  process.exit(lines.length ? 1 : 0);
}

client.on("serverInfo", (info) => console.log(`connected to ${info.name} at ${opts.url}`));
client.on("advertise", (advertised) => {
  for (const channel of advertised) {
    let decode = null;
    try {
      decode = decoderOf(channel.schemaEncoding, channel.schemaName, schemaBytes(channel));
    } catch (err) {
      undecodable.set(channel.topic, `schema ${channel.schemaName}: ${err.message}`);
    }
    if (!decode) continue;
    subs.set(client.subscribe(channel.id), { topic: channel.topic, schema: channel.schemaName, decode });
    channels++;
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const s = subs.get(subscriptionId);
  if (!s) return;
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  try {
    if (tree.observe(s.topic, s.schema, s.decode(bytes), timestamp)) lastMessage = Date.now();
  } catch (err) {
    undecodable.set(s.topic, err.message);
  }
});
client.on("error", (err) => {
  console.error(`${opts.url}: ${err.message}`);
  process.exit(2);
});
client.on("close", () => finish("the server closed the connection"));

const started = Date.now();
setInterval(() => {
  const now = Date.now();
  if (lastMessage && now - lastMessage > opts.idle * 1000) finish(`idle for ${opts.idle} s`);
  else if (now - started > opts.timeout * 1000) finish(`timed out after ${opts.timeout} s`);
}, 100);
process.on("SIGINT", () => finish("interrupted"));
process.on("SIGTERM", () => finish("terminated"));
