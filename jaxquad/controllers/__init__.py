"""Tracking controllers, all with the signature (gains, model, reference, measurement, state) -> (f, tau, state')."""
