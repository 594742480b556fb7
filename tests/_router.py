"""A bare Zenoh router for tests: ``python tests/_router.py tcp/127.0.0.1:PORT``.

Devices and a ``wynda serve --mode client`` both connect to it, so the devices' sessions and
their advanced publishers' caches outlive the service when a test kills it. Multicast scouting
is off; it runs until SIGTERM or SIGINT (or is killed by its PID)."""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh


def main(endpoint: str) -> int:
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(config):
        print(f"router listening on {endpoint}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
