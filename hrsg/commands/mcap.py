"""``hrsg mcap info RUN.mcap``, ``hrsg mcap filter IN OUT``, ``hrsg mcap recover IN OUT``."""

from __future__ import annotations

import argparse
import json
from typing import Any

from pipeline.errors import InputError

NAME = "mcap"
HELP = "inspect, slice and recover MCAP recordings (hrsg mcap info|filter|recover)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="mcap_command", metavar="SUBCOMMAND")
    sub.required = True
    info = sub.add_parser("info", help="topics, counts, schemas, time range, metadata",
                          description="Summarise RUN.mcap: topics with message counts, "
                          "schemas and time ranges, the run metadata and attachments, and "
                          "whether an audit manifest is beside it.")
    info.add_argument("file", metavar="RUN.mcap")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.add_argument("--digests", action="store_true",
                      help="also print a payload SHA-256 per topic (order-independent; "
                      "health excluded): equal digests = identical streams")
    flt = sub.add_parser("filter", help="copy a slice of a recording (topics, time range)",
                         description="Copy the messages of IN whose topic matches a --topic "
                         "glob (fnmatch, repeatable; default every topic) and whose log time "
                         "(t_ns) lies in [--start, --end] into OUT: a complete MCAP with the "
                         "same schemas, channels, metadata and attachments, and an audit "
                         "manifest beside it.")
    flt.add_argument("file", metavar="IN.mcap")
    flt.add_argument("out", metavar="OUT.mcap")
    flt.add_argument("--topic", metavar="GLOB", action="append", default=None,
                     help="e.g. 'hrsg/u1/sample' or 'hrsg/*/health/*' (repeatable)")
    flt.add_argument("--start", metavar="T", help="ISO time or offset from the file's first "
                     "message, e.g. +10m")
    flt.add_argument("--end", metavar="T", help="ISO time or offset (inclusive), e.g. +2h")
    flt.add_argument("--json", action="store_true", help="print the counts as JSON")
    rec = sub.add_parser("recover", help="every complete message of a truncated or corrupt "
                         "file", description="Walk IN record by record and copy every "
                         "message of every intact chunk into OUT (a complete MCAP with a "
                         "manifest); damaged chunks are skipped and counted, a cut file "
                         "loses its last, unfinished chunk. Exit 0 when something was "
                         "recovered.")
    rec.add_argument("file", metavar="IN.mcap")
    rec.add_argument("out", metavar="OUT.mcap")
    rec.add_argument("--json", action="store_true", help="print the counts as JSON")


def _info(path: str, digests: bool) -> dict[str, Any]:
    from dataclasses import asdict

    from services.runtime.config import format_t_ns
    from services.storage.mcap_store import is_mcap, manifest_path, scan, topic_digests

    if not is_mcap(path):
        with open(path, "rb"):
            pass  # FileNotFoundError / IsADirectoryError -> one line from the CLI
        raise InputError("not an MCAP file (bad magic)", file=path)
    res = scan(path)
    out: dict[str, Any] = {
        "file": path,
        "library": res.library,
        "profile": res.profile,
        "complete": res.complete,
        "error": res.error,
        "messages": res.message_count,
        "start_ns": res.start_ns,
        "end_ns": res.end_ns,
        "start": None if res.start_ns is None else format_t_ns(res.start_ns),
        "end": None if res.end_ns is None else format_t_ns(res.end_ns),
        "topics": {t: asdict(s) for t, s in sorted(res.topics.items())},
        "schemas": res.schemas,
        "metadata": res.metadata,
        "attachments": [{"name": n, "media_type": m, "bytes": b} for n, m, b in res.attachments],
        "manifest": manifest_path(path).exists(),
    }
    if digests and res.ok:
        out["digests"] = topic_digests(path)
    return out


def _tool(args: argparse.Namespace) -> int:
    from services.storage.mcap_tools import filter_mcap, recover_mcap

    if args.mcap_command == "filter":
        res = filter_mcap(args.file, args.out, args.topic or (), args.start, args.end)
    else:
        res = recover_mcap(args.file, args.out)
    if args.json:
        print(json.dumps(res.to_json(), indent=2))
    else:
        print(f"{res.out}: {res.messages_out:,} of {res.messages_in:,} messages from "
              f"{res.source}" + ("" if res.complete_input else " (input not finished)"))
        for topic, n in sorted(res.topics_out.items()):
            print(f"  {topic}  {n:,}")
        if args.mcap_command == "recover":
            print(f"  chunks: {res.chunks_read:,} intact, {res.chunks_damaged:,} damaged "
                  "(skipped)")
            for d in res.damage:
                print(f"  {d}")
            lost = res.lost()
            if lost:
                print("  lost against the manifest: " + ", ".join(
                    f"{t} {n:,}" for t, n in lost.items()))
    if args.mcap_command == "recover" and res.messages_out == 0:
        raise InputError("nothing could be recovered: " + "; ".join(res.damage),
                         file=res.source)
    return 0


def run(args: argparse.Namespace) -> int:
    if args.mcap_command in ("filter", "recover"):
        return _tool(args)
    info = _info(args.file, args.digests)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0 if info["error"] is None else 2
    from services.runtime.config import format_t_ns

    state = "complete" if info["complete"] else "NOT finished"
    if info["error"]:
        state += f" ({info['error']})"
    print(f"{info['file']}: {state}; written by {info['library'] or '?'}")
    print(f"  {info['messages']:,} messages, {info['start']} .. {info['end']}")
    width = max((len(t) for t in info["topics"]), default=5)
    print(f"  {'topic':<{width}}  {'messages':>10}  schema            first .. last")
    for topic, st in info["topics"].items():
        span = ""
        if st["first_t_ns"] is not None:
            span = f"{format_t_ns(st['first_t_ns'])} .. {format_t_ns(st['last_t_ns'])}"
        print(f"  {topic:<{width}}  {st['count']:>10,}  {st['schema'] or '(none)':<16}  {span}")
    for name, meta in info["metadata"].items():
        print(f"  metadata {name}:")
        for k, v in meta.items():
            text = v if len(v) <= 100 else v[:97] + "..."
            print(f"    {k}: {text}".replace("\n", " "))
    for a in info["attachments"]:
        print(f"  attachment {a['name']} ({a['media_type']}, {a['bytes']:,} bytes)")
    print(f"  manifest: {'present' if info['manifest'] else 'absent'}")
    for topic, d in info.get("digests", {}).items():
        print(f"  digest {topic}: {d}")
    if info["error"]:
        raise InputError(f"corrupt or truncated MCAP: {info['error']}", file=info["file"])
    return 0
