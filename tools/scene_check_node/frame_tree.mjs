// The transform tree of a stream of Foxglove messages, and whether every message's frame_id resolves to
// `map` at its log time: /tf_static links hold at any time, a /tf link from its first stamp on. Used by
// check.mjs (a file, through @mcap/core) and live.mjs (`unloc view`, through @foxglove/ws-protocol).
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

export const ROOT = "map";
const NEVER = 2n ** 63n;
const MAX_DEPTH = 64;

/** A function decoding one message of the schema to a plain object, or null for an encoding it cannot read. */
export function decoderOf(schemaEncoding, schemaName, schemaBytes) {
  if (schemaEncoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(schemaBytes);
    const type = protobuf.Root.fromDescriptor(set).lookupType(schemaName);
    return (data) => type.toObject(type.decode(data), { longs: Number, defaults: true });
  }
  if (schemaEncoding === "jsonschema") {
    const text = new TextDecoder();
    return (data) => JSON.parse(text.decode(data));
  }
  return null;
}

function stampNs(t) {
  return BigInt(t?.seconds ?? 0) * 1_000_000_000n + BigInt(t?.nanos ?? 0);
}

export class FrameTree {
  constructor() {
    this.static = new Map(); // child -> parent
    this.dynamic = new Map(); // child -> {parent, first stamp}
    this.seen = new Map(); // "topic\0frame" -> {topic, frame, times: bigint[]}
    this.count = 0;
  }

  /** Take one decoded message: a transform extends the tree; a frame_id (a transform's parent) is kept to
   * check. Whether the message had a frame (or was a transform). */
  observe(topic, schemaName, value, logTime) {
    this.count++;
    let frame = value.frame_id ?? value.frameId;
    if (schemaName === "foxglove.FrameTransform") {
      const child = value.child_frame_id ?? value.childFrameId;
      const parent = value.parent_frame_id ?? value.parentFrameId;
      if (topic === "/tf_static") {
        this.static.set(child, parent);
        return true;
      }
      const stamp = stampNs(value.timestamp);
      const link = this.dynamic.get(child);
      if (!link) this.dynamic.set(child, { parent, first: stamp });
      else if (stamp < link.first) link.first = stamp;
      frame = parent;
    }
    if (!frame) return false;
    const key = `${topic}\0${frame}`;
    let entry = this.seen.get(key);
    if (!entry) this.seen.set(key, (entry = { topic, frame, times: [] }));
    entry.times.push(BigInt(logTime));
    return true;
  }

  /** The earliest time from which `frame` resolves to the root (NEVER if it does not). */
  resolvesFrom(frame) {
    let from = 0n;
    for (let i = 0; i < MAX_DEPTH; i++) {
      if (frame === ROOT) return from;
      if (this.static.has(frame)) frame = this.static.get(frame);
      else if (this.dynamic.has(frame)) {
        const link = this.dynamic.get(frame);
        if (link.first > from) from = link.first;
        frame = link.parent;
      } else return NEVER;
    }
    return NEVER;
  }

  /** One line per topic (and per /tf_static child) that does not resolve, each naming `source`. */
  problems(source) {
    const bad = new Map(); // topic -> {frame, first, n}
    for (const { topic, frame, times } of this.seen.values()) {
      const from = this.resolvesFrom(frame);
      const late = times.filter((t) => t < from);
      if (!late.length) continue;
      const first = late.reduce((a, b) => (b < a ? b : a));
      const b = bad.get(topic);
      if (!b) bad.set(topic, { frame, first, n: late.length });
      else b.n += late.length;
    }
    for (const child of this.static.keys()) {
      if (this.resolvesFrom(child) === NEVER) bad.set("/tf_static", { frame: child, first: 0n, n: 1 });
    }
    return [...bad].map(([topic, b]) =>
      `${source}: ${topic}: ${b.n} message(s) whose frame '${b.frame}' does not resolve to ${ROOT} (the first at ${b.first} ns)`);
  }
}
