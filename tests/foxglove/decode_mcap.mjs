// Decode MCAP files with Foxglove's own TypeScript readers (the Foxglove app's path for
// ros2msg + cdr channels) and print one JSON document on stdout:
//   node decode_mcap.mjs FILE...
// For each file: header, channels, CRC and summary checks, and every message decoded, in
// file order, as [topic, logTime, sequence, value]. Typed arrays become arrays, bigints and
// non-finite floats become strings, so the caller can compare with its own decoding.
// A failure in a file is reported in its "error" field (the script exits 1 then).
import { open, readFile } from "node:fs/promises";

import { crc32 } from "@foxglove/crc";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

export function plain(v) {
  if (typeof v === "number") {
    return Number.isFinite(v) ? v : String(v);
  }
  if (typeof v === "bigint") return v.toString();
  if (ArrayBuffer.isView(v)) return Array.from(v, plain);
  if (Array.isArray(v)) return v.map(plain);
  if (v && typeof v === "object") {
    const out = {};
    for (const [k, x] of Object.entries(v)) out[k] = plain(x);
    return out;
  }
  return v;
}

export function readerFor(schema) {
  if (schema.encoding !== "ros2msg") {
    throw new Error(`schema ${schema.name}: encoding ${schema.encoding}, expected ros2msg`);
  }
  const text = new TextDecoder().decode(schema.data);
  return new MessageReader(parse(text, { ros2: true }));
}

export function decodeOne(reader, data, what) {
  const value = reader.readMessage(data);
  if (reader.lastReadHadTrailingBytes()) {
    throw new Error(`${what}: ${data.byteLength - reader.lastReadByteLength()} trailing bytes ` +
      "after decoding (schema and payload disagree)");
  }
  return plain(value);
}

async function checkFile(path, decompressHandlers) {
  const out = { file: path, checks: {} };
  const bytes = new Uint8Array(await readFile(path));

  // 1. The validating stream reader: every record, chunk CRCs checked.
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true, includeChunks: true });
  stream.append(bytes);
  const schemas = new Map();
  const channels = new Map();
  const readers = new Map();
  const messages = [];
  const counts = { Chunk: 0, MessageIndex: 0, ChunkIndex: 0, Statistics: 0, Metadata: 0,
    MetadataIndex: 0, SummaryOffset: 0, DataEnd: 0, Footer: 0 };
  let statistics;
  let dataEnd;
  const metadata = [];
  let chunksWithoutCrc = 0;
  for (let rec; (rec = stream.nextRecord()) !== undefined;) {
    if (rec.type in counts) counts[rec.type] += 1;
    if (rec.type === "Chunk" && rec.uncompressedCrc === 0) chunksWithoutCrc += 1;
    if (rec.type === "Header") out.header = { profile: rec.profile, library: rec.library };
    else if (rec.type === "Schema") schemas.set(rec.id, rec);
    else if (rec.type === "Channel") {
      channels.set(rec.id, rec);
      if (!readers.has(rec.id)) {
        const schema = schemas.get(rec.schemaId);
        if (!schema) throw new Error(`channel ${rec.topic}: unknown schema ${rec.schemaId}`);
        if (rec.messageEncoding !== "cdr") {
          throw new Error(`channel ${rec.topic}: message encoding ${rec.messageEncoding}`);
        }
        readers.set(rec.id, readerFor(schema));
      }
    } else if (rec.type === "Message") {
      const ch = channels.get(rec.channelId);
      const what = `${ch.topic} message #${rec.sequence}`;
      messages.push([ch.topic, rec.logTime.toString(), rec.sequence,
        decodeOne(readers.get(rec.channelId), rec.data, what)]);
    } else if (rec.type === "Statistics") statistics = rec;
    else if (rec.type === "DataEnd") dataEnd = rec;
    else if (rec.type === "Metadata") metadata.push(rec.name);
  }
  if (!stream.done()) throw new Error("the stream reader did not reach a complete file");
  out.checks.stream_complete = true;
  if (chunksWithoutCrc) throw new Error(`${chunksWithoutCrc} chunks carry no CRC`);
  out.checks.chunk_crcs = counts.Chunk;
  out.records = counts;
  out.metadata = metadata;

  // 2. The data-section CRC (DataEnd): all bytes before the DataEnd record.
  const idxFh = await open(path, "r");
  try {
    const indexed = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(idxFh), decompressHandlers });
    // Initialize checked the summary CRC (footer) and read the summary section.
    out.checks.summary_crc = indexed.footer.summaryCrc !== 0;
    const end = Number(indexed.dataEndOffset);
    const crc = crc32(bytes.subarray(0, end));
    if (!dataEnd || dataEnd.dataSectionCrc === 0) throw new Error("no data-section CRC written");
    if (crc !== dataEnd.dataSectionCrc) {
      throw new Error(`data-section CRC ${crc} != recorded ${dataEnd.dataSectionCrc}`);
    }
    out.checks.data_section_crc = true;

    // 3. Summary and index: statistics, chunk indexes and the messages read through them.
    const st = indexed.statistics;
    if (!st || !statistics) throw new Error("no Statistics record");
    if (Number(st.messageCount) !== messages.length) {
      throw new Error(`Statistics.messageCount ${st.messageCount} != ${messages.length} messages`);
    }
    const perChannel = {};
    for (const m of messages) perChannel[m[0]] = (perChannel[m[0]] ?? 0) + 1;
    for (const [id, n] of st.channelMessageCounts) {
      const topic = indexed.channelsById.get(id).topic;
      if (Number(n) !== (perChannel[topic] ?? 0)) {
        throw new Error(`Statistics count of ${topic} is ${n}, the file holds ${perChannel[topic] ?? 0}`);
      }
    }
    if (indexed.chunkIndexes.length !== counts.Chunk) {
      throw new Error(`${indexed.chunkIndexes.length} chunk indexes for ${counts.Chunk} chunks`);
    }
    if (indexed.metadataIndexes.length !== metadata.length) {
      throw new Error(`${indexed.metadataIndexes.length} metadata indexes for ${metadata.length} records`);
    }
    let n = 0;
    const idxReaders = new Map();
    for await (const m of indexed.readMessages({ validateCrcs: true })) {
      const ch = indexed.channelsById.get(m.channelId);
      if (!idxReaders.has(m.channelId)) {
        idxReaders.set(m.channelId, readerFor(indexed.schemasById.get(ch.schemaId)));
      }
      decodeOne(idxReaders.get(m.channelId), m.data, `${ch.topic} (indexed)`);
      n += 1;
    }
    if (n !== messages.length) throw new Error(`indexed reader read ${n} of ${messages.length} messages`);
    out.checks.indexed_messages = n;
    out.statistics = { messageCount: Number(st.messageCount),
      messageStartTime: st.messageStartTime.toString(), messageEndTime: st.messageEndTime.toString(),
      chunkCount: st.chunkCount, channelCount: st.channelCount, schemaCount: st.schemaCount };
    out.channels = [...indexed.channelsById.values()].map((c) => {
      const s = indexed.schemasById.get(c.schemaId);
      return { topic: c.topic, schema: s.name, schemaEncoding: s.encoding,
        messageEncoding: c.messageEncoding, metadata: Object.fromEntries(c.metadata) };
    });
  } finally {
    await idxFh.close();
  }
  out.messages = messages;
  return out;
}

const isMain = process.argv[1] && import.meta.url.endsWith(process.argv[1].split("/").pop());
if (isMain) {
  const decompressHandlers = await loadDecompressHandlers();
  const results = [];
  let failed = false;
  for (const path of process.argv.slice(2)) {
    try {
      results.push(await checkFile(path, decompressHandlers));
    } catch (err) {
      failed = true;
      results.push({ file: path, error: String(err && err.stack ? err.stack : err) });
    }
  }
  process.stdout.write(JSON.stringify(results));
  process.exitCode = failed ? 1 : 0;
}
