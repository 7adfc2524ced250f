"""Layer 3, simulation: the integrators, the closed loops (continuous and sampled-data), the one rollout driver,
batching over devices, and the tracking metrics. Imports jaxquad.core, .model and .control."""
