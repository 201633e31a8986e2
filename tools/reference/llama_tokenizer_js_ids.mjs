// The peer of tests/real_tokenizer.rs: encodes each string of a JSON array read from stdin with the
// npm package llama-tokenizer-js (BOS and the leading "▁" added, as LLaMA's SentencePiece does) and
// prints the id lists as one JSON array.
//
//   node tools/reference/llama_tokenizer_js_ids.mjs PATH/TO/llama-tokenizer.js < prompts.json
import { pathToFileURL } from "node:url";

const [modulePath] = process.argv.slice(2);
if (!modulePath) {
  console.error("usage: llama_tokenizer_js_ids.mjs PATH/TO/llama-tokenizer.js < prompts.json");
  process.exit(2);
}
const { default: tokenizer } = await import(pathToFileURL(modulePath).href);
let input = "";
for await (const chunk of process.stdin) input += chunk;
const texts = JSON.parse(input);
process.stdout.write(JSON.stringify(texts.map((t) => tokenizer.encode(t))));
