// Reads MCAP files with Foxglove's TypeScript reader (@mcap/core, @mcap/support for zstd):
// the stream reader on every file, the indexed reader (the summary, as Foxglove opens a
// file) on complete ones. Prints one JSON line per file:
// {"file", "messages", "truncated", "indexed_messages"}.
//
//     node tests/interop/mcap_check.mjs FILE...
import { readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";

const decompressHandlers = await loadDecompressHandlers();

for (const file of process.argv.slice(2)) {
  const bytes = new Uint8Array(await readFile(file));
  const stream = new McapStreamReader({ decompressHandlers });
  stream.append(bytes);
  let messages = 0;
  let truncated = false;
  try {
    for (let r; (r = stream.nextRecord()); ) {
      if (r.type === "Message") messages += 1;
    }
    truncated = !stream.done();
  } catch {
    truncated = true;
  }
  let indexed = null;
  if (!truncated) {
    const readable = {
      size: async () => BigInt(bytes.length),
      read: async (offset, size) => bytes.subarray(Number(offset), Number(offset + size)),
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    indexed = 0;
    for await (const _ of reader.readMessages()) indexed += 1;
  }
  console.log(JSON.stringify({ file, messages, truncated, indexed_messages: indexed }));
}
