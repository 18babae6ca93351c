"""``srpt export RUN_DIR --mcap OUT.mcap``: a run folder as an MCAP recording.

Foxglove's well-known schemas in protobuf encoding, on simulated time; the topic → schema
mapping is in ``tools/MCAP_FORMAT.md`` (:mod:`tools.mcap_export`).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a run folder as an MCAP recording (Foxglove)",
                       description=__doc__)
    p.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="a run folder (runs/<id>)")
    p.add_argument("--mcap", metavar="OUT.mcap", type=Path, required=True,
                   help="the MCAP file to write")
    p.set_defaults(func=run_export)


def print_export(result: dict, out: Path) -> None:
    topics = result["topics"]
    print(f"wrote {out}: {sum(topics.values())} messages on {len(topics)} topics")
    for topic, n in topics.items():
        print(f"  {topic:<36}{n:>8}")
    for note in result["notes"]:
        print(f"note: {note}")


def run_export(args: argparse.Namespace) -> int:
    from tools.mcap_export import export_mcap

    result = export_mcap(args.run_dir, args.mcap)
    print_export(result, args.mcap)
    return 0
