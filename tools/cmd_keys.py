"""``srpt keys``: key files for authenticated messages (``common/auth.py``).

``srpt keys init PATH`` writes a new key file (mode 0600) from a fresh random secret: give
it to the vehicle and the operator. ``srpt keys export PATH --role netem OUT`` writes the
part of it one role needs; the proxy's part holds none of the end-to-end keys, so the
proxy's host cannot make messages the vehicle or the operator would accept. Nodes read a
key file with ``--keys FILE`` (or ``auth.key_file`` in the run file), or its text from
``$SRPT_KEYS``. ``srpt run`` needs none: without one it makes a secret for the run.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="make key files for authenticated messages",
                       description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    ks = p.add_subparsers(dest="keys_command", metavar="ACTION")
    ks.required = True
    init = ks.add_parser("init", help="write a new key file (mode 0600; never overwrites)")
    init.add_argument("path", type=Path, help="the key file to create")
    init.set_defaults(func=run_init)
    exp = ks.add_parser("export", help="write the part of a key file one role needs")
    exp.add_argument("path", type=Path, help="a key file (srpt keys init)")
    exp.add_argument("--role", required=True, choices=("vehicle", "operator", "netem"),
                     help="the role whose keys to export")
    exp.add_argument("out", type=Path, help="the key file to create for that role")
    exp.set_defaults(func=run_export)


def _save(ring, path: Path) -> None:
    try:
        ring.save(path)
    except FileExistsError:
        raise ValueError(f"{path} exists; not overwriting a key file") from None
    print(f"wrote {path} (mode 0600): {', '.join(sorted(ring.keys))}")


def run_init(args: argparse.Namespace) -> int:
    from common.auth import Keyring

    _save(Keyring.generate(), args.path)
    return 0


def run_export(args: argparse.Namespace) -> int:
    from common.auth import Keyring

    _save(Keyring.load(args.path).for_role(args.role), args.out)
    return 0
