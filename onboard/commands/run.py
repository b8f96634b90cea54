"""``onboard run``: the service, until SIGTERM or SIGINT."""

from __future__ import annotations

import sys

HELP = "run the onboard service (MAVLink in, position targets out)"


def add_arguments(p):
    p.add_argument("--config", help="YAML configuration (default: built-in, flies the sim bridge)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (local time)")
    p.add_argument("--log-dir", help="override logging.log_dir")
    p.add_argument("--mission-id", help="override mission_id")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="start a new belief: the mission's checkpoint is renamed aside, not resumed",
    )


def run(args) -> int:
    import dataclasses
    import logging
    import signal

    from onboard.config import ConfigError, load_config

    try:
        config = load_config(args.config)
        if args.mission_id:
            config = dataclasses.replace(config, mission_id=args.mission_id)
    except ConfigError as e:
        print(f"onboard run: error: {e}", file=sys.stderr)
        return 2
    logging.getLogger().setLevel(config.logging.level)
    from onboard.service import Service

    try:
        service = Service(config, log_dir=args.log_dir, resume=not args.fresh)
    except (ValueError, OSError) as e:
        print(f"onboard run: error: {e}", file=sys.stderr)
        return 2
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: service.stop())
    service.run(duration_s=args.duration)
    return 0
