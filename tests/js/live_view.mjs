// Watches tailctl's live view with Foxglove's own client (@foxglove/ws-protocol) and prints
// what it saw as JSON on stdout, for tests/test_official_live_view.py.
//   node live_view.mjs ws://HOST:PORT MESSAGES TIMEOUT_S
// Subscribes to every advertised channel and stops once MESSAGES arrived on /tail/pressure
// (or TIMEOUT_S passed). Each payload is parsed as JSON and checked for its schema's fields.
import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: no named exports for node
import WebSocket from "ws"; // node 20 has no WebSocket client of its own

const { FoxgloveClient } = wsProtocol;

const [url, wanted, timeoutS] = process.argv.slice(2);
const out = { serverInfo: null, channels: [], topics: {}, missing: {}, notJson: 0, errors: [] };
const channels = new Map(); // subscription id -> channel
const decoder = new TextDecoder();

/** The property names a payload must carry: its JSON schema's, nested objects as a.b. */
function fields(schema, prefix = "") {
  return Object.entries(schema.properties ?? {}).flatMap(([name, sub]) =>
    sub.type === "object" ? fields(sub, `${prefix}${name}.`) : [`${prefix}${name}`],
  );
}

function has(payload, path) {
  return path.split(".").reduce((o, k) => (o != null && k in o ? o[k] : undefined), payload) !== undefined;
}

const client = new FoxgloveClient({
  ws: new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]),
});
const finish = () => {
  client.close();
  process.stdout.write(JSON.stringify(out) + "\n");
  process.exit(0);
};
setTimeout(finish, Number(timeoutS) * 1000);

client.on("error", (error) => out.errors.push(String(error?.message ?? error)));
client.on("serverInfo", (info) => {
  out.serverInfo = { name: info.name, capabilities: info.capabilities };
});
client.on("advertise", (advertised) => {
  for (const channel of advertised) {
    const { topic, encoding, schemaName, schemaEncoding } = channel;
    out.channels.push({ topic, encoding, schemaName, schemaEncoding });
    const expected = fields(JSON.parse(channel.schema));
    channels.set(client.subscribe(channel.id), { topic, expected });
    out.topics[topic] = 0;
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const { topic, expected } = channels.get(subscriptionId);
  out.topics[topic] += 1;
  let payload;
  try {
    payload = JSON.parse(decoder.decode(data));
  } catch {
    out.notJson += 1;
    return;
  }
  for (const path of expected.filter((p) => !has(payload, p))) {
    out.missing[`${topic}:${path}`] = (out.missing[`${topic}:${path}`] ?? 0) + 1;
  }
  if (out.topics["/tail/pressure"] >= Number(wanted)) finish();
});
