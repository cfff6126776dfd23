"""``python -m arcoord.device.simulator EUROC_DIR``: register at the orchestrator (or use a saved reply),
stream the folder in real time, print what came back."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.errors import ArcoordError
from arcoord.device.sdk.client import DeviceClock, register, unregister
from arcoord.device.simulator.streamer import stream_sequence


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m arcoord.device.simulator", description=__doc__)
    parser.add_argument("sequence", type=Path, help="EuRoC ASL folder (or its mav0)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--api", help="orchestrator URL to register at, e.g. http://127.0.0.1:7700")
    source.add_argument("--registration", type=Path, help="a saved POST /v1/devices reply (JSON)")
    parser.add_argument(
        "--admin-token", default=None,
        help="the orchestrator's admin token, sent as a bearer token (default: $ARCOORD_ADMIN_TOKEN; prefer the "
             "variable: arguments show in the process list)",
    )
    parser.add_argument(
        "--app-key", default=None,
        help="register with the space's application key instead (default: $ARCOORD_APP_KEY); the device then stays "
             "registered (only the admin unregisters)",
    )
    parser.add_argument(
        "--ca-file", type=Path, default=None,
        help="verify an https:// orchestrator and a wss:// gateway by this CA's certificates (PEM; default: "
             "$ARCOORD_CA_FILE, else the system's trust)",
    )
    parser.add_argument("--space", default="demo")
    parser.add_argument("--device", default="sim0")
    parser.add_argument("--engines", default=None, help="engines preset to ask for (default: the orchestrator's)")
    parser.add_argument("--frames", type=int, default=None, help="stream at most this many frames")
    parser.add_argument("--start", type=int, default=0, help="first frame")
    parser.add_argument("--clock-offset-ms", type=float, default=0.0, help="device clock offset to simulate")
    parser.add_argument("--clock-drift-ppm", type=float, default=0.0, help="device clock drift to simulate")
    parser.add_argument("--tum", type=Path, help="write the returned trajectory (TUM, sequence stamps)")
    parser.add_argument("--json", type=Path, help="write the summary (JSON)")
    parser.add_argument("--pose-timeout", type=float, default=2.0, help="seconds to wait for the last poses")
    parser.add_argument("--keep", action="store_true",
                        help="with --api: leave the device registered afterwards (default: unregister it)")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        sequence = read_euroc(args.sequence)
        ca_file = args.ca_file if args.ca_file is not None else (os.environ.get("ARCOORD_CA_FILE") or None)
        if args.api:
            admin_token = args.admin_token if args.admin_token is not None else os.environ.get("ARCOORD_ADMIN_TOKEN")
            app_key = args.app_key if args.app_key is not None else os.environ.get("ARCOORD_APP_KEY")
            reply = register(args.api, args.space, args.device, DeviceCalibration.of_sequence(sequence),
                             engines=args.engines, admin_token=admin_token, app_key=app_key, ca_file=ca_file)
        else:
            reply = json.loads(args.registration.read_text())
        clock = DeviceClock(round(args.clock_offset_ms * 1e6), args.clock_drift_ppm)
        try:
            result = stream_sequence(reply, sequence, clock=clock, max_frames=args.frames, start_frame=args.start,
                                     pose_timeout_s=args.pose_timeout, tum_path=args.tum, ca_file=ca_file)
        finally:
            if args.api and not args.keep and not app_key:  # it registered itself: its services need not outlive it
                unregister(args.api, args.space, args.device, admin_token, ca_file=ca_file)
    except ArcoordError as exc:
        print(f"arcoord.device.simulator: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"arcoord.device.simulator: error: {exc}", file=sys.stderr)
        return 1
    summary = result.summary() | {"stages": result.stage_summary()}
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
