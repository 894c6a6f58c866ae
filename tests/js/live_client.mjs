#!/usr/bin/env node
// A Foxglove WebSocket client written against the protocol's public npm packages alone
// (@foxglove/ws-protocol, @foxglove/rosmsg, @foxglove/rosmsg2-serialization): it shares no
// code with the lapd bridge.  It subscribes to channels, decodes every CDR payload by the
// ros2msg schema the server advertised, and writes what it received.
//
// usage: node live_client.mjs --url ws://127.0.0.1:8765 [--topics all|T1,T2,...]
//                             [--out FILE.jsonl] [--timeout S] [--connect-timeout S]
// Ends when the server closes the connection (the graph stopped), on SIGINT/SIGTERM or after
// --timeout seconds; prints one JSON summary line on stdout: per topic the advertised
// encoding, schema name and schema encoding, and the count of messages decoded.
// --out: one JSON line per message: {"topic", "log_time_ns" (string), "message"}.
import fs from "node:fs";
import process from "node:process";

import rosmsg from "@foxglove/rosmsg";
import serialization from "@foxglove/rosmsg2-serialization";
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

// CommonJS packages: their exports come as the default import.
const { parse } = rosmsg;
const { MessageReader } = serialization;
const { FoxgloveClient } = wsProtocol;

// foxglove-sdk servers speak "foxglove.sdk.v1", the same protocol as "foxglove.websocket.v1".
const SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

function parseArgs(argv) {
  const args = { url: "", topics: "all", out: "", timeout: 600, connectTimeout: 60 };
  for (let i = 0; i < argv.length; i += 2) {
    const [key, value] = [argv[i], argv[i + 1]];
    if (value === undefined) throw new Error(`${key} needs a value`);
    if (key === "--url") args.url = value;
    else if (key === "--topics") args.topics = value;
    else if (key === "--out") args.out = value;
    else if (key === "--timeout") args.timeout = Number(value);
    else if (key === "--connect-timeout") args.connectTimeout = Number(value);
    else throw new Error(`unknown argument ${key}`);
  }
  if (!args.url) throw new Error("--url is required");
  return args;
}

// JSON of a decoded message: bigints as strings, typed arrays as arrays.
function toJson(value) {
  return JSON.stringify(value, (_key, v) => {
    if (typeof v === "bigint") return v.toString();
    if (ArrayBuffer.isView(v)) return Array.from(v);
    return v;
  });
}

function main() {
  const args = parseArgs(process.argv.slice(2));
  const wanted = args.topics === "all" ? null : new Set(args.topics.split(",").filter(Boolean));
  const out = args.out ? fs.createWriteStream(args.out) : null;
  const deadline = Date.now() + args.connectTimeout * 1000;
  const summary = {};
  let client = null;
  let finished = false;

  const finish = (code) => {
    if (finished) return;
    finished = true;
    const done = () => {
      process.stdout.write(`${JSON.stringify({ channels: summary })}\n`);
      process.exit(code);
    };
    try {
      client?.close();
    } catch {
      // already closed
    }
    if (out) out.end(done);
    else done();
  };

  // One connection attempt; until the first one opens, a refused one is retried every 0.2 s
  // (the bridge may still be starting).
  const attempt = () => {
    const bySubscription = new Map();
    let opened = false;
    client = new FoxgloveClient({ ws: new WebSocket(args.url, SUBPROTOCOLS) });
    client.on("open", () => {
      opened = true;
    });
    client.on("advertise", (channels) => {
      for (const channel of channels) {
        if (wanted && !wanted.has(channel.topic)) continue;
        const info = {
          encoding: channel.encoding,
          schemaName: channel.schemaName,
          schemaEncoding: channel.schemaEncoding ?? "",
          count: 0,
          errors: 0,
        };
        summary[channel.topic] = info;
        if (channel.encoding !== "cdr" || info.schemaEncoding !== "ros2msg") continue;
        const reader = new MessageReader(parse(channel.schema, { ros2: true }));
        const id = client.subscribe(channel.id);
        bySubscription.set(id, { topic: channel.topic, reader, info });
      }
    });
    client.on("message", ({ subscriptionId, timestamp, data }) => {
      const entry = bySubscription.get(subscriptionId);
      if (!entry) return;
      let message;
      try {
        message = entry.reader.readMessage(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
      } catch (err) {
        entry.info.errors += 1;
        entry.info.lastError = String(err);
        return;
      }
      entry.info.count += 1;
      if (out) {
        out.write(`{"topic":${JSON.stringify(entry.topic)},"log_time_ns":"${timestamp}","message":${toJson(message)}}\n`);
      }
    });
    client.on("error", (err) => {
      if (opened) process.stderr.write(`live_client: ${err?.message ?? err}\n`);
    });
    client.on("close", () => {
      if (opened) finish(0);
      else if (Date.now() < deadline) setTimeout(attempt, 200);
      else {
        process.stderr.write(`live_client: cannot connect to ${args.url}\n`);
        finish(2);
      }
    });
  };

  process.on("SIGINT", () => finish(0));
  process.on("SIGTERM", () => finish(0));
  setTimeout(() => finish(0), args.timeout * 1000).unref();
  attempt();
}

try {
  main();
} catch (err) {
  process.stderr.write(`live_client: ${err.message}\n`);
  process.exit(2);
}
