"""Layer 1, the physical world: vehicle parameters (3.24) (params), the rigid body (dynamics), the reference and its
derivatives (3.7)-(3.16) (reference) and its feasibility (feasibility), the rotors (rotors) and the plant's rotor block
with its motor lag (propulsion), drag and wind (aerodynamics) and Dryden gusts (turbulence), the Mambo's sensors with
the Measurement a controller receives (sensors), its estimator (estimators) and the sampling of initial conditions
(initial_conditions). Imports only jaxquad.core."""
