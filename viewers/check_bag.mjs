// Reads a last_ros bag as Foxglove does: its MCAP library, ROS 2 .msg parser and CDR decoder (the
// packages Foxglove's app uses for ROS 2 MCAP files), so what passes here is what a Foxglove panel reads.
//
//   npm ci --prefix viewers && node viewers/check_bag.mjs BAG.mcap [--layout LAYOUT.json] [--frame OUT.ppm]
//
// Checks: every message decodes by its stored schema; every sensor_msgs/msg/Image is an rgb8 frame an
// Image panel draws (step = 3 x width, data = step x height) stamped as one of the bag's observations
// (frames required unless a --layout names no image topic); with --layout, every topic and field a panel
// of the layout names is in the bag, with a message. --frame writes the
// first frame as a PPM. Exit 1 on any failure, naming it.
import { open } from "node:fs/promises";
import { readFileSync, writeFileSync } from "node:fs";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";

const args = process.argv.slice(2);
const option = (name) => (args.includes(name) ? args.splice(args.indexOf(name), 2)[1] : undefined);
const layoutPath = option("--layout"), framePath = option("--frame");
const [path] = args;
if (!path) {
  console.error("usage: check_bag.mjs BAG.mcap [--layout LAYOUT.json] [--frame OUT.ppm]");
  process.exit(2);
}
const file = await open(path, "r");
const readable = {
  size: async () => BigInt((await file.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    await file.read(buf, 0, Number(size), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
const failures = [];
const decoders = new Map();
for (const [id, schema] of reader.schemasById) {
  if (schema.encoding !== "ros2msg") failures.push(`schema ${schema.name}: encoding ${schema.encoding}, not ros2msg`);
  else decoders.set(id, new MessageReader(parse(new TextDecoder().decode(schema.data), { ros2: true })));
}
const counts = {}, firsts = new Map(), observed = new Set(), frameStamps = [];
let first = null;
const key = (s) => `${s.sec}.${s.nanosec}`;
for await (const m of reader.readMessages()) {
  const channel = reader.channelsById.get(m.channelId);
  const type = reader.schemasById.get(channel.schemaId).name;
  const msg = decoders.get(channel.schemaId).readMessage(m.data);
  counts[channel.topic] = (counts[channel.topic] ?? 0) + 1;
  if (!firsts.has(channel.topic)) firsts.set(channel.topic, msg);
  if (type === "last_ros_msgs/msg/Observation") observed.add(key(msg.stamp));
  if (type === "sensor_msgs/msg/Image") {
    const n = frameStamps.push(key(msg.header.stamp));
    if (!(msg.encoding === "rgb8" && msg.width > 0 && msg.height > 0 && msg.step === 3 * msg.width
          && msg.data.length === msg.step * msg.height && msg.is_bigendian === 0)) {
      failures.push(`${channel.topic} frame ${n}: ${msg.width}x${msg.height} ${msg.encoding}, step ${msg.step}, ` +
                    `${msg.data.length} bytes: not an rgb8 frame`);
    }
    first ??= msg;
  }
}
const unmatched = frameStamps.filter((s) => !observed.has(s)).length;
if (unmatched) failures.push(`${unmatched} of ${frameStamps.length} frames carry no observation's stamp`);
let wantsFrames = true;  // without a layout, or with one that has an image topic: frames are what is checked
if (layoutPath) {
  // a panel names "/topic" or "/topic.field.field"; topic names hold no dots
  const layout = JSON.parse(readFileSync(layoutPath, "utf8"));
  wantsFrames = Object.values(layout.configById).some((c) => c.imageMode?.imageTopic);
  const named = [];
  for (const [panel, config] of Object.entries(layout.configById)) {
    if (config.imageMode?.imageTopic) named.push([panel, config.imageMode.imageTopic]);
    if (config.topicPath) named.push([panel, config.topicPath]);
    for (const p of config.paths ?? []) named.push([panel, p.value]);
  }
  const topics = new Set([...reader.channelsById.values()].map((c) => c.topic));
  for (const [panel, value] of named) {
    const [topic, ...fields] = value.split(".");
    if (!topics.has(topic)) { failures.push(`${layoutPath}: ${panel} names ${topic}, which the bag has not`); continue; }
    let msg = firsts.get(topic);
    if (msg === undefined) { failures.push(`${layoutPath}: ${panel}: ${topic} holds no message`); continue; }
    for (const f of fields) {
      if (msg === null || typeof msg !== "object" || !(f in msg)) {
        failures.push(`${layoutPath}: ${panel} names ${value}: no field ${f}`);
        break;
      }
      msg = msg[f];
    }
  }
}
if (!frameStamps.length && wantsFrames) failures.push("no sensor_msgs/msg/Image frames (was the bridge's render on?)");
if (framePath && first) {
  writeFileSync(framePath, Buffer.concat([Buffer.from(`P6 ${first.width} ${first.height} 255\n`), Buffer.from(first.data)]));
}
console.log(JSON.stringify({ bag: path, messages: counts, frames: frameStamps.length,
                             frame: first && `${first.width}x${first.height} ${first.encoding}` }));
for (const f of failures) console.error(`${path}: ${f}`);
process.exit(failures.length ? 1 : 0);
