"""RotorPy 3.0.0 as a peer: its own SE3 controller flying its Crazyflie on a circle, sequential (numpy, scipy) and
batched (torch), timed as simulated seconds per wall second. Runs in its own environment (torch and rotorpy are no
dependency of jaxquad): benchmarks/run_all.py makes one with --peers and calls this script with it.

    python benchmarks/rotorpy_peer.py --duration 30 --batch-sizes 1 100 1000 --out rotorpy.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

import numpy as np
import torch
from rotorpy.controllers.quadrotor_control import BatchedSE3Control, SE3Control
from rotorpy.estimators.nullestimator import NullEstimator
from rotorpy.sensors.external_mocap import MotionCapture
from rotorpy.sensors.imu import BatchedImu, Imu
from rotorpy.simulate import simulate, simulate_batch
from rotorpy.trajectories.circular_traj import BatchedThreeDCircularTraj, ThreeDCircularTraj
from rotorpy.vehicles.crazyflie_params import quad_params
from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams, Multirotor
from rotorpy.wind.default_winds import BatchedNoWind, NoWind
from rotorpy.world import World

RADIUS, FREQ, DT = 1.0, 1.0 / (2 * np.pi), 0.01
"""A unit circle once per 2 pi s (the thesis' (3.8) in x, y), RotorPy's default 100 Hz step."""


class Circles(BatchedThreeDCircularTraj):
    """BatchedThreeDCircularTraj given its time as a tensor: simulate_batch passes numpy times, which the yaw term of
    RotorPy 3.0.0's update cannot multiply with its tensor of yaw flags."""

    def update(self, t):
        return super().update(torch.as_tensor(t, dtype=torch.double))


def initial_state(n_rotors: int = 4) -> dict:
    hover = 1788.53  # rad/s, the Crazyflie's hover speed
    return {
        "x": np.zeros(3),
        "v": np.zeros(3),
        "q": np.array([0.0, 0.0, 0.0, 1.0]),
        "w": np.zeros(3),
        "wind": np.zeros(3),
        "rotor_speeds": np.full(n_rotors, hover),
    }


def sequential(duration: float) -> dict:
    world = World.empty([-5, 5, -5, 5, -5, 5])
    vehicle = Multirotor(quad_params, initial_state=initial_state())
    traj = ThreeDCircularTraj(
        center=np.zeros(3), radius=np.array([RADIUS, RADIUS, 0.0]), freq=np.array([FREQ, FREQ, 0.0])
    )
    mocap = MotionCapture(
        sampling_rate=int(1 / DT),
        mocap_params={
            "pos_noise_density": np.zeros(3),
            "vel_noise_density": np.zeros(3),
            "att_noise_density": np.zeros(3),
            "rate_noise_density": np.zeros(3),
            "vel_artifact_max": 0,
            "vel_artifact_prob": 0,
            "rate_artifact_max": 0,
            "rate_artifact_prob": 0,
        },
    )
    t0 = time.perf_counter()
    simulate(
        world,
        initial_state(),
        vehicle,
        SE3Control(quad_params),
        traj,
        NoWind(),
        Imu(),
        mocap,
        NullEstimator(),
        duration,
        DT,
        0.25,
        use_mocap=False,
        terminate=False,
    )
    wall = time.perf_counter() - t0
    return {"mode": "sequential (numpy)", "batch": 1, "run_s": wall, "sim_seconds_per_wall_second": duration / wall}


def batched(duration: float, B: int) -> dict:
    device = torch.device("cpu")
    params = BatchedMultirotorParams([quad_params] * B, B, device)
    x0 = {
        k: torch.tensor(np.broadcast_to(v, (B, *v.shape)).copy(), dtype=torch.double, device=device)
        for k, v in initial_state().items()
    }
    vehicles = BatchedMultirotor(params, B, x0, device, integrator="rk4")
    trajs = Circles(
        np.zeros((B, 3)),
        np.tile([RADIUS, RADIUS, 0.0], (B, 1)),
        np.tile([FREQ, FREQ, 0.0], (B, 1)),
        np.zeros(B, bool),
        device=device,
    )
    world = World.empty([-5, 5, -5, 5, -5, 5])
    t0 = time.perf_counter()
    simulate_batch(
        world,
        x0,
        vehicles,
        BatchedSE3Control(params, B, device),
        trajs,
        BatchedNoWind(B),
        BatchedImu(B, device=device),
        np.full(B, duration),
        DT,
        0.25,
        terminate=False,
        check_collisions=False,
    )
    wall = time.perf_counter() - t0
    return {
        "mode": "batched (torch, rk4)",
        "batch": B,
        "run_s": wall,
        "sim_seconds_per_wall_second": B * duration / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rows = [sequential(args.duration)] + [batched(args.duration, B) for B in args.batch_sizes]
    for r in rows:
        r |= {"peer": "RotorPy 3.0.0", "duration_s": args.duration, "dtype": "float64", "dt_s": DT}
        print(f"{r['mode']:<22} B = {r['batch']:>5}  {r['sim_seconds_per_wall_second']:10.1f} sim s / wall s")
    doc = {
        "rows": rows,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "host": platform.processor() or platform.machine(),
        # the provenance common.provenance() gives the JAX benchmarks (this environment has no JAX)
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.system()} {platform.machine()}, {os.cpu_count()} cores",
        "device": f"torch {torch.__version__} on the CPU, {torch.get_num_threads()} threads",
        "device_count": 1,
    }
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(doc, fh, indent=1)
    os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
