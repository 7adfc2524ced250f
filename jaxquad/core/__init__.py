"""Layer 0, pure mathematics and plumbing that knows nothing of drones: SO(3) (so3), time derivatives by forward mode
(jets), splitting a batch over devices (parallel) and atomic file output (files)."""
