"""``etpo keys new PLANT-ID [--out FILE] [--force]``: provision a plant's stream key.

The key file (32 random bytes, mode 0600) is given to the plant's sensor and to its observers
with ``--key FILE`` (or put in a ``--key-dir`` directory as ``<plant-id>.key``, the default name).
"""

from __future__ import annotations

import argparse

from etpo.shared.keys import validate_plant_id
from etpo.shared.stream_auth import KEY_SUFFIX, write_key

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Write a new random stream key for one plant (32 bytes, mode 0600): the sensor signs every sample and "
    "status with it (HMAC-SHA256) and the observer verifies them. Keep it secret; never commit it."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("new",), help="new: write a new key")
    parser.add_argument("plant_id", metavar="PLANT-ID", help="the plant the key is for")
    parser.add_argument("--out", metavar="FILE", help=f"key file to write (default ./<PLANT-ID>{KEY_SUFFIX})")
    parser.add_argument("--force", action="store_true", help="replace an existing key file")


def run(args: argparse.Namespace) -> int:
    plant_id = validate_plant_id(args.plant_id)
    path = write_key(args.out or f"{plant_id}{KEY_SUFFIX}", force=args.force)
    print(f"etpo keys: wrote the stream key of {plant_id} to {path} (mode 600; give it to the sensor and observers)")
    return 0
