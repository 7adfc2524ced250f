"""Fly 64 Mambos from perturbed starts on the thesis' circle (3.8) under the state-feedback controller, print the
batch's metrics and plot the flights.

    python examples/batch_and_plot.py [--duration 30] [--out out/examples]
"""

import argparse

import numpy as np

import jaxquad as jq


def main(duration: float = 30.0, out: str = "out/examples") -> dict:
    scenario = jq.load(
        {
            "name": "circle-batch",
            "gains": {"k0": 1.0},  # Section 6.1's gains
            "batch": {"size": 64, "position": 0.5, "attitude": 0.3},  # starts around rest at the origin
            "simulation": {"duration": duration, "solver": "rk4", "dt": 0.025, "output_dt": 0.05},
        }
    )
    run = jq.run_scenario(scenario)  # one compiled program, split over all cores
    m = run.rollout.metrics
    print(f"{run.batch_size} flights of {duration} s in {run.run_s:.3f} s (compiled in {run.compile_s:.1f} s)")
    print(
        f"mean position error {np.mean(m.mean_position_error):.4f} m, settled {int(np.sum(m.settled))}, "
        f"diverged {int(np.sum(m.diverged))}"
    )
    path = jq.save_figure(jq.plot_run(run), f"{out}/batch.png")
    print(f"wrote {path}")
    return {"mean_position_error": m.mean_position_error, "diverged": m.diverged, "plot": path}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="flight length [s]")
    ap.add_argument("--out", default="out/examples", help="folder for the plot")
    args = ap.parse_args()
    main(args.duration, args.out)
