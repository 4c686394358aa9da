// Independent Foxglove WebSocket client for the tests: the npm @foxglove/ws-protocol
// FoxgloveClient over the npm `ws` socket. It subscribes to every advertised channel and
// writes one JSON line per event to --out (or stdout):
//   {"ev":"open","protocol":...}
//   {"ev":"serverInfo","name":...,"capabilities":[...],"dataStartTime":...,"dataEndTime":...}
//   {"ev":"advertise","channels":[{id,topic,encoding,schemaName,schemaEncoding,schema}]}
//   {"ev":"message","topic":...,"log_time":"<ns as decimal string>","data":"<utf-8 payload>"}
//   {"ev":"playbackState","status":0..3,"current_time":"<ns>","speed":...,"did_seek":...,
//    "request_id":...}            (decoded here: ws-protocol 0.8.0 predates this opcode)
//   {"ev":"status",...}, {"ev":"error","text":...}, {"ev":"close","code":...}
//
// Options:
//   --url ws://127.0.0.1:PORT   server (required)
//   --out FILE                  JSON lines (default stdout)
//   --topics a,b                subscribe to these topics only (default every channel)
//   --idle-exit S               exit S seconds after the last message (once one came)
//   --max-s S                   exit after S seconds in any case (default 120)
//   --until-topic T --until-text X   exit once a message on T whose payload contains X
//                               came (then --linger S more seconds, default 0.5)
//   --stall-after N             after N messages stop reading the socket (a stuck client);
//                               it keeps the connection open until --max-s
//   --control-after N --command play|pause --speed X [--seek NS]
//                               after N messages on --control-topic (default any), send one
//                               playback control request (opcode 3) with request id "req-1"
//   (--seek +S: S seconds after the server's dataStartTime)
//   --ready-file F              touch F once every advertised channel is subscribed
//   --play-on-ready             send a play request (--speed) once subscribed
//   --retry-s S                 keep trying to connect for S seconds (default 20)
//   --resume-after S            with --stall-after: read again S seconds after stalling
import fs from "node:fs";
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const args = process.argv.slice(2);
function opt(name, dflt) {
  const i = args.indexOf(`--${name}`);
  return i >= 0 && i + 1 < args.length ? args[i + 1] : dflt;
}
const url = opt("url");
if (!url) {
  console.error("client.mjs: --url is required");
  process.exit(2);
}
const out = opt("out") ? fs.openSync(opt("out"), "w") : 1;
const topicsOpt = opt("topics");
const onlyTopics = topicsOpt ? new Set(topicsOpt.split(",")) : null;
const idleExitS = opt("idle-exit") ? Number(opt("idle-exit")) : null;
const maxS = Number(opt("max-s", "120"));
const untilTopic = opt("until-topic");
const untilText = opt("until-text");
const lingerS = Number(opt("linger", "0.5"));
const stallAfter = opt("stall-after") ? Number(opt("stall-after")) : null;
const controlAfter = opt("control-after") ? Number(opt("control-after")) : null;
const controlTopic = opt("control-topic");
const command = opt("command", "play");
const speed = Number(opt("speed", "1"));
const seek = opt("seek");
const readyFile = opt("ready-file");
const playOnReady = args.includes("--play-on-ready");
const retryS = Number(opt("retry-s", "20"));
const resumeAfterS = opt("resume-after") ? Number(opt("resume-after")) : null;
const t0 = Date.now();

function emit(obj) {
  fs.writeSync(out, JSON.stringify(obj) + "\n");
}

const SUBPROTOCOL = "foxglove.sdk.v1"; // what foxglove-sdk 0.30 servers accept
const decoder = new TextDecoder();
let ws = null;
let client = null;
let opened = false;
const channels = new Map(); // channel id -> channel
const subs = new Map(); // subscription id -> channel
let messages = 0;
let controlSeen = 0;
let controlSent = false;
let playSent = false;
let dataStartNs = 0n;
let idleTimer = null;
let stalled = false;
let stalledOnce = false;
let finishing = false;

function finish(code = 0) {
  if (finishing) return;
  finishing = true;
  try {
    ws.close();
  } catch {
    // already closed
  }
  setTimeout(() => process.exit(code), 100);
}
setTimeout(() => finish(0), maxS * 1000);

function sendControl(cmd, spd, seekNs, rid) {
  // PlaybackControlRequest: opcode 3, command u8 (0 play, 1 pause), speed f32, had_seek u8,
  // seek_time u64, request_id_len u32, request_id (foxglove-sdk ws_protocol).
  const id = Buffer.from(rid, "utf8");
  const buf = Buffer.alloc(1 + 1 + 4 + 1 + 8 + 4 + id.length);
  let o = 0;
  buf.writeUInt8(3, o); o += 1;
  buf.writeUInt8(cmd === "pause" ? 1 : 0, o); o += 1;
  buf.writeFloatLE(spd, o); o += 4;
  buf.writeUInt8(seekNs !== undefined ? 1 : 0, o); o += 1;
  buf.writeBigUInt64LE(seekNs !== undefined ? BigInt(seekNs) : 0n, o); o += 8;
  buf.writeUInt32LE(id.length, o); o += 4;
  id.copy(buf, o);
  ws.send(buf);
  emit({ ev: "controlSent", command: cmd, speed: spd, seek: seekNs ?? null, request_id: rid });
}

let retrying = false;

function connect() {
  ws = new WebSocket(url, [SUBPROTOCOL, FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  client = new FoxgloveClient({ ws });
  // Playback state (server opcode 5) is newer than ws-protocol 0.8.0's parser: decode it from
  // the raw frame (status u8, current_time u64, speed f32, did_seek u8, request_id_len u32, id).
  ws.addEventListener("message", (event) => {
    const d = event.data;
    if (!(d instanceof ArrayBuffer)) return;
    const v = new DataView(d);
    if (v.byteLength < 1 || v.getUint8(0) !== 5) return;
    let o = 1;
    const status = v.getUint8(o); o += 1;
    const t = v.getBigUint64(o, true); o += 8;
    const sp = v.getFloat32(o, true); o += 4;
    let didSeek = null;
    let rest = v.byteLength - o;
    if (rest >= 5) {
      // 0.30: a did_seek byte before the request id
      const maybeLen = v.getUint32(o + 1, true);
      if (maybeLen === rest - 5) {
        didSeek = v.getUint8(o) !== 0;
        o += 1;
      }
    }
    const n = v.getUint32(o, true); o += 4;
    const rid = decoder.decode(new Uint8Array(d, o, n));
    emit({ ev: "playbackState", status, current_time: t.toString(), speed: sp, did_seek: didSeek,
           request_id: rid || null });
  });

  client.on("open", () => {
    opened = true;
    emit({ ev: "open", protocol: ws.protocol });
  });
  client.on("error", (e) => {
    const text = String(e && e.message ? e.message : e);
    if (!opened && (Date.now() - t0) / 1000 < retryS) {
      retrying = true;
      return;
    }
    if (text.includes("Unrecognized server opcode in binary message: 5")) return; // handled above
    emit({ ev: "error", text });
  });
  client.on("close", (e) => {
    if (!opened && retrying) {
      retrying = false;
      setTimeout(connect, 200);
      return;
    }
    emit({ ev: "close", code: e.code });
    finish(0);
  });
  client.on("serverInfo", (info) => {
    if (info.dataStartTime) {
      dataStartNs = BigInt(info.dataStartTime.sec) * 1000000000n + BigInt(info.dataStartTime.nsec);
    }
    emit({ ev: "serverInfo", ...info });
  });
  client.on("status", (s) => emit({ ev: "status", ...s }));
  client.on("advertise", (chs) => {
    emit({ ev: "advertise", channels: chs });
    for (const ch of chs) {
      channels.set(ch.id, ch);
      if (onlyTopics && !onlyTopics.has(ch.topic)) continue;
      const sid = client.subscribe(ch.id);
      subs.set(sid, ch);
    }
    if (readyFile) fs.writeFileSync(readyFile, String(subs.size));
    if (playOnReady && !playSent) {
    playSent = true;
    sendControl("play", speed, undefined, "play-1");
  }
  });
  client.on("unadvertise", (ids) => emit({ ev: "unadvertise", ids }));
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    if (stalled && resumeAfterS === null) return;
    const ch = subs.get(subscriptionId);
    const text = decoder.decode(data);
    messages += 1;
    emit({ ev: "message", topic: ch ? ch.topic : `#${subscriptionId}`,
           log_time: timestamp.toString(), data: text });
    if (stallAfter !== null && !stalledOnce && messages >= stallAfter) {
      stalledOnce = true;
      stalled = true;
      emit({ ev: "stalled", after: messages });
      ws._socket.pause(); // stop reading: the kernel buffers fill, the server's queue too
      if (resumeAfterS !== null) {
        setTimeout(() => {
          stalled = false;
          emit({ ev: "resumed" });
          ws._socket.resume();
        }, resumeAfterS * 1000);
      }
      return;
    }
    if (controlAfter !== null && !controlSent && (!controlTopic || ch?.topic === controlTopic)) {
      controlSeen += 1;
      if (controlSeen >= controlAfter) {
      controlSent = true;
      let target = seek;
      if (seek !== undefined && seek.startsWith("+")) {
        target = (dataStartNs + BigInt(Math.round(Number(seek.slice(1)) * 1e9))).toString();
      }
      sendControl(command, speed, target, "req-1");
    }
    }
    if (untilTopic && ch && ch.topic === untilTopic && (!untilText || text.includes(untilText))) {
      setTimeout(() => finish(0), lingerS * 1000);
    }
    if (idleExitS !== null) {
      if (idleTimer) clearTimeout(idleTimer);
      idleTimer = setTimeout(() => finish(0), idleExitS * 1000);
    }
  });
}

connect();
