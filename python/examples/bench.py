"""Teams per second through the Python client (D++, standard setting), one request at a time.

    stepstone serve --service stepstone &
    python examples/bench.py --service stepstone
"""

import argparse
import time

import numpy as np

from stepstone_client import Client


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--service", default="stepstone")
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    with Client(args.service) as client:
        for teams in (30, 3000):
            weights = np.random.default_rng(3).standard_normal((teams, client.agents, client.weights_per_agent)).astype(np.float32)
            client.evaluate(weights)
            start, done = time.monotonic(), 0
            while time.monotonic() - start < args.seconds:
                client.evaluate(weights)
                done += teams
            print(f"{teams:>6} teams per request: {done / (time.monotonic() - start):>10.0f} teams/s")


if __name__ == "__main__":
    main()
