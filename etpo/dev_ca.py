"""``etpo dev-ca``: make a development CA, certificates, passwords and the secured Zenoh configurations.

A thin command over :func:`etpo.shared.secure.make_dev_ca` (which documents every file); it
needs nothing but the installed package, so it works from a wheel and in the Docker image.
``--plant`` is required, and repeatable: the sensor credential opens the keys of the plants named and
no other, and every plant (``--plant '*'``) only when asked (issue 17: any holder of a ``*`` credential
could write any plant).
"""

from __future__ import annotations

import argparse

from etpo.shared.secure import make_dev_ca

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Make a development CA (EC P-256), router/sensor/observer certificates, usrpwd.txt with random passwords "
    "and OUTDIR/zenoh/*.json5 rendered from the shipped templates. Keys, usrpwd.txt and the rendered "
    "configurations are secrets (mode 600): never commit OUTDIR. An existing CA and existing passwords in "
    "OUTDIR are kept."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("outdir", metavar="OUTDIR", help="output directory (created)")
    parser.add_argument(
        "sans",
        nargs="*",
        metavar="SAN",
        help="extra subject alternative name of every certificate, IP:ADDRESS or DNS:NAME: each name or address "
        "a node is reached at (Zenoh checks it on connect); localhost, 127.0.0.1, ::1 and the role names "
        "are always there",
    )
    parser.add_argument(
        "--config-certs-dir",
        metavar="DIR",
        help="certificate directory written into the configurations (default: OUTDIR, absolute); "
        "/etc/etpo/certs for docker-compose, which mounts OUTDIR there",
    )
    parser.add_argument(
        "--plant",
        required=True,
        action="append",
        metavar="ID",
        help="a plant whose keys the sensor credential may write under router-secure; repeat it for several "
        "(required: a credential for every plant only when asked, with --plant '*' alone; each plant's streams "
        "are also signed with its own stream key, etpo keys new)",
    )


def run(args: argparse.Namespace) -> int:
    out = make_dev_ca(args.outdir, sans=args.sans, plants=args.plant, config_certs_dir=args.config_certs_dir)
    extra = f" (extra SANs: {', '.join(args.sans)})" if args.sans else ""
    plants = "every plant" if args.plant == ["*"] else ", ".join(dict.fromkeys(args.plant))
    print(f"etpo dev-ca: development CA and certificates in {out}{extra}; the sensor credential writes {plants}")
    print(f"etpo dev-ca: configurations in {out / 'zenoh'}; keys, usrpwd.txt and zenoh/*.json5 are secrets")
    return 0
