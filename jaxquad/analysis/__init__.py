"""Layer 4, analyses of the closed loop: Lyapunov functions (5.9), (5.27) and their rates, the altitude error
systems, stiffness and one sampled loop's stability over Ts. Imports the layers below."""
