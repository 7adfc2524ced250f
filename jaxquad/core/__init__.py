"""Layer 0, pure mathematics and plumbing that knows nothing of drones: SO(3) (so3), time derivatives by forward mode
(jets), splitting a batch over devices (parallel), atomic file output (files), lowered programs kept across processes
(programs) and Ctrl-C that is never lost (interrupts)."""
