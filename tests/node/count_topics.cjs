// Independent MCAP check: stream every record of FILE with @mcap/core and print {topic: count} as JSON.
const { readFileSync } = require("node:fs");
const { McapStreamReader } = require("@mcap/core");
const { decompress } = require("fzstd");

const reader = new McapStreamReader({
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
  validateCrcs: true,
});
reader.append(readFileSync(process.argv[2]));
const channels = new Map();
const counts = {};
let profile = null;
for (let rec; (rec = reader.nextRecord()) !== undefined; ) {
  if (rec.type === "Header") profile = rec.profile;
  else if (rec.type === "Channel") channels.set(rec.id, rec.topic);
  else if (rec.type === "Message") {
    const topic = channels.get(rec.channelId);
    counts[topic] = (counts[topic] ?? 0) + 1;
  }
}
if (!reader.done()) throw new Error("file ended before its footer");
console.log(JSON.stringify({ profile, counts }));
