// Reads an MCAP file with Foxglove's own reader (@mcap/core) and prints what it found as
// JSON on stdout, for tests/test_official_readers.py to compare with what was written.
//   node mcap_read.mjs indexed FILE   McapIndexedReader: footer, summary, message indexes
//   node mcap_read.mjs stream FILE    McapStreamReader: front to back, as far as it goes
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";

const [mode, file] = process.argv.slice(2);

/** An IReadable over a file handle: the indexed reader asks for byte ranges. */
function readable(handle, size) {
  return {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      await handle.read(buffer, 0, buffer.length, Number(offset));
      return buffer;
    },
  };
}

function tally(out, topic, message) {
  out.topics[topic] = (out.topics[topic] ?? 0) + 1;
  out.messages += 1;
  try {
    JSON.parse(new TextDecoder().decode(message.data));
  } catch {
    out.notJson += 1;
  }
}

async function indexed() {
  const handle = await open(file, "r");
  try {
    const { size } = await handle.stat();
    const reader = await McapIndexedReader.Initialize({ readable: readable(handle, size) });
    const out = { topics: {}, messages: 0, notJson: 0, ordered: true };
    let last = 0n;
    for await (const message of reader.readMessages()) {
      tally(out, reader.channelsById.get(message.channelId).topic, message);
      out.ordered &&= message.logTime >= last; // the indexed reader yields log-time order
      last = message.logTime;
    }
    const stats = reader.statistics;
    out.statistics = {
      messageCount: Number(stats.messageCount),
      channelCount: stats.channelCount,
      schemaCount: stats.schemaCount,
      chunkCount: stats.chunkCount,
      metadataCount: stats.metadataCount,
      attachmentCount: stats.attachmentCount,
      channelMessageCounts: Object.fromEntries(
        [...stats.channelMessageCounts].map(([id, n]) => [reader.channelsById.get(id).topic, Number(n)]),
      ),
    };
    out.chunkIndexes = reader.chunkIndexes.length;
    out.library = reader.header.library;
    out.metadata = [];
    for await (const m of reader.readMetadata()) out.metadata.push(m.name);
    out.attachments = [];
    for await (const a of reader.readAttachments()) out.attachments.push(a.name);
    return out;
  } finally {
    await handle.close();
  }
}

async function stream() {
  const reader = new McapStreamReader();
  reader.append(await readFile(file));
  const out = { topics: {}, messages: 0, notJson: 0 };
  const channels = new Map();
  for (let rec; (rec = reader.nextRecord()); ) {
    if (rec.type === "Channel") channels.set(rec.id, rec.topic);
    if (rec.type === "Message") tally(out, channels.get(rec.channelId), rec);
  }
  out.complete = reader.done();
  return out;
}

const out = await (mode === "indexed" ? indexed() : stream());
process.stdout.write(JSON.stringify(out) + "\n");
