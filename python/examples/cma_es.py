"""Optimise a rover team with CMA-ES on D++ rewards served by `stepstone serve`.

Every rover runs the same policy (101 weights for the standard 8-9-2 network), so CMA-ES
searches 101 dimensions; each generation's candidates go to the server as one request of
`popsize` teams, and a candidate's fitness is its team's summed D++ reward (CMA-ES minimises,
so the negative). Prints, per generation, the best summed D++ and that team's G.

    stepstone serve --service stepstone &
    python examples/cma_es.py --service stepstone --generations 40
"""

import argparse

import cma
import numpy as np

from stepstone_client import Client


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--service", default="stepstone")
    parser.add_argument("--generations", type=int, default=40)
    parser.add_argument("--popsize", type=int, default=16)
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()

    with Client(args.service) as client:
        dims = client.weights_per_agent
        es = cma.CMAEvolutionStrategy(np.zeros(dims), args.sigma, {"popsize": args.popsize, "seed": args.seed, "verbose": -9})
        print(f"CMA-ES on {client.agents} rovers x {dims} shared weights, population {args.popsize}")
        for generation in range(args.generations):
            candidates = np.asarray(es.ask(), dtype=np.float32)
            teams = np.repeat(candidates[:, None, :], client.agents, axis=1)
            rewards = client.evaluate(teams, reward="Dpp")
            fitness = rewards["Dpp"].sum(axis=1)
            es.tell(list(candidates.astype(np.float64)), list(-fitness.astype(np.float64)))
            best = int(np.argmax(fitness))
            print(
                f"generation {generation:3d}: best summed D++ {fitness[best]:8.3f}, its G {rewards['G'][best, 0]:8.3f}, "
                f"mean c {rewards['c'].mean():5.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
