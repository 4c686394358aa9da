"""``hrsg verify RUN.mcap``: check an MCAP recording's CRCs, structure and audit manifest."""

from __future__ import annotations

import argparse

from pipeline.errors import InputError

NAME = "verify"
HELP = "check an MCAP recording: CRCs, complete structure, audit manifest"
DESCRIPTION = (
    "Read RUN.mcap with the mcap stream reader and CRC validation (chunks and data section), "
    "check that it was finished (footer), and compare it with RUN.mcap.manifest.json: "
    "SHA-256 of the file and, per topic, message count and first/last t_ns. Exit 0 when "
    "everything matches; 2 with one line naming the problem otherwise."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", metavar="RUN.mcap", nargs="+", help="recording(s) to verify")
    p.add_argument("--no-manifest", action="store_true",
                   help="do not require the audit manifest (CRCs and structure only)")


def run(args: argparse.Namespace) -> int:
    from services.storage.mcap_store import verify

    for path in args.files:
        rep = verify(path, require_manifest=not args.no_manifest)
        if not rep.ok:
            raise InputError("; ".join(rep.problems), file=path)
        res = rep.scan
        what = "CRCs valid, manifest matches" if rep.manifest else "CRCs valid"
        print(f"{path}: OK: {res.message_count:,} messages on {len(res.topics)} topics, {what}")
    return 0
