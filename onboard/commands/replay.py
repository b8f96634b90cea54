"""``onboard replay LOG.tlog ...``: the service's pipeline over a recorded flight."""

from __future__ import annotations

import sys

HELP = "replay a flight's .tlog through the service's pipeline (estimate, plots, summary)"


def _ne(text: str) -> tuple[float, float]:
    import argparse

    try:
        n, e = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NORTH,EAST in metres, got {text!r}") from None
    return n, e


def add_arguments(p):
    p.add_argument("logs", nargs="+", metavar="LOG.tlog",
                   help="the service's or MAVProxy's tlog; several files are replayed in order "
                   "(a resumed flight)")  # fmt: skip
    p.add_argument("--config", help="YAML/JSON configuration (default: config.yaml beside the "
                   "first log when the service wrote one, else the built-in defaults)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--report", metavar="DIR", help="write PNG plots and summary.md here")
    p.add_argument("--realtime", action="store_true", help="pace by the logged times")
    p.add_argument("--serve", metavar="HOST:PORT", nargs="?", const="127.0.0.1:8090",
                   help="show the replay on the live view's page (default 127.0.0.1:8090), "
                        "paced by the logged times, and keep serving it until Ctrl-C")
    p.add_argument("--export", metavar="DIR",
                   help="write DIR/mission.kml and DIR/mission.geojson (estimate, 50/90 %% "
                        "credible regions, track)")
    p.add_argument("--emitter-ned", type=_ne, metavar="N,E",
                   help="the true emitter (north, east from the field corner, m): adds the error")


def run(args) -> int:
    import json
    import logging
    import time

    from onboard.config import ConfigError, load_config
    from onboard.replay import config_beside, replay, write_report

    log = logging.getLogger("onboard.replay")
    config_path = args.config or config_beside(args.logs[0])
    try:
        config = load_config(config_path)
    except ConfigError as e:
        print(f"onboard replay: error: {e}", file=sys.stderr)
        return 2
    log.info("replaying %d log(s) with %s", len(args.logs),
             f"configuration {config_path}" if config_path else "the built-in configuration")
    view = None
    if args.serve:
        from onboard.webview import LiveView

        try:
            view = LiveView(args.serve).start()
        except (OSError, ValueError) as e:
            print(f"onboard replay: error: cannot serve on {args.serve}: {e}", file=sys.stderr)
            return 2
        print(f"live view: {view.url}", file=sys.stderr, flush=True)
    try:
        result = replay(args.logs, config, realtime=args.realtime or view is not None, view=view)
    except (FileNotFoundError, OSError) as e:
        print(f"onboard replay: error: {e}", file=sys.stderr)
        return 2
    if result.messages == result.bad_data:
        print(f"onboard replay: error: no MAVLink message in {', '.join(args.logs)} "
              f"({result.bad_data} undecodable): not a telemetry log", file=sys.stderr)
        return 2
    summary = result.summary(args.emitter_ned)
    if args.export:
        from onboard.geo_export import MissionView, export

        for path in export(MissionView.of(result.pipeline), args.export):
            log.info("wrote %s", path)
    if args.report:
        for path in write_report(result, args.report, args.emitter_ned):
            log.info("wrote %s", path)
    if args.json:
        print(json.dumps(summary))
    else:
        flight = summary["flight_s"]
        print(
            f"{summary['messages']} messages, {summary['measurements']} readings: estimate "
            f"{result.pipeline.estimate().describe(result.pipeline.config.field.origin)}"
            + (f", error {summary['error_m']:.1f} m" if "error_m" in summary else "")
            + (f", {flight:.0f} s after engagement" if flight is not None else "")
            + f"; rejects {summary['rejects'] or 'none'}"
        )
    if view is not None:
        print(f"the replay has ended; still serving {view.url} (Ctrl-C stops)",
              file=sys.stderr, flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            view.stop()
    return 0
