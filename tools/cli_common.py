"""Argument helpers shared by the ``srpt`` sub-commands (STYLE 7: one config helper).

Kept apart from the command modules so that they import it, not each other.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_config_args(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeatable ``--set key=value``, shared by every command."""
    p.add_argument("--config", type=Path, default=None, help="run configuration (TOML)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a setting, e.g. vehicle.speed_kph=18 "
                   "(repeatable; the value is read as TOML)")
