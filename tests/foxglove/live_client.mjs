// A Foxglove WebSocket protocol client (Foxglove's own @foxglove/ws-protocol client over the
// `ws` package) that subscribes to topics, decodes what arrives with Foxglove's ROS 2 readers,
// and prints one JSON document on stdout:
//   node live_client.mjs URL COUNT TIMEOUT_MS TOPIC...
// It ends once every TOPIC has delivered COUNT messages (exit 0) or at the timeout (exit 1,
// with "error" set). Output: serverInfo, the advertised channels, and per topic the messages
// as {timestamp, value, data (base64 of the CDR bytes)}.
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

import { decodeOne, readerFor } from "./decode_mcap.mjs";

const { FoxgloveClient } = wsProtocol;

const [url, countArg, timeoutArg, ...topics] = process.argv.slice(2);
const count = Number(countArg);
const out = { url, serverInfo: null, subprotocol: null, channels: [], messages: {} };
for (const t of topics) out.messages[t] = [];

// foxglove-sdk servers speak "foxglove.sdk.v1" (the Foxglove app offers it); older servers
// "foxglove.websocket.v1". Both are the same ws-protocol v1 messages.
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const bySub = new Map();

function finish(error) {
  if (error) out.error = String(error);
  process.stdout.write(JSON.stringify(out));
  process.exitCode = error ? 1 : 0;
  try { client.close(); } catch { /* closing anyway */ }
  setTimeout(() => process.exit(process.exitCode), 50);
}

const timer = setTimeout(() => finish(`timed out after ${timeoutArg} ms`), Number(timeoutArg));

client.on("open", () => { out.subprotocol = ws.protocol; });
client.on("error", (err) => { clearTimeout(timer); finish(`websocket error: ${err?.message ?? err}`); });
client.on("serverInfo", (info) => { out.serverInfo = info; });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out.channels.push(ch);
    if (!topics.includes(ch.topic)) continue;
    try {
      const reader = readerFor({ name: ch.schemaName, encoding: ch.schemaEncoding,
        data: new TextEncoder().encode(ch.schema) });
      if (ch.encoding !== "cdr") throw new Error(`${ch.topic}: encoding ${ch.encoding}`);
      bySub.set(client.subscribe(ch.id), { topic: ch.topic, reader });
    } catch (err) {
      clearTimeout(timer);
      finish(`cannot decode channel ${ch.topic}: ${err}`);
    }
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const sub = bySub.get(subscriptionId);
  if (!sub) return;
  const list = out.messages[sub.topic];
  if (list.length >= count) return;
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  try {
    list.push({ timestamp: timestamp.toString(), value: decodeOne(sub.reader, bytes, sub.topic),
      data: Buffer.from(bytes).toString("base64") });
  } catch (err) {
    clearTimeout(timer);
    finish(`cannot decode a message on ${sub.topic}: ${err}`);
    return;
  }
  if (topics.every((t) => out.messages[t].length >= count)) {
    clearTimeout(timer);
    finish(null);
  }
});
