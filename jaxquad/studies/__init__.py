"""Layer 5, studies over many rollouts: gradient tuning (tuning) and gain/path/start sweeps (sweep). They take built
objects (controller, loop, parameters), never configuration files. Imports the layers below."""
