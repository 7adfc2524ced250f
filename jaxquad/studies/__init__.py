"""Layer 5, studies over many rollouts: gain tuning (tuning: adam and the gradient-free searches behind one driver),
gain/path/start sweeps (sweep), the convergence study (convergence), the sample-time study (sample_time) and the
saturation comparison's sweep (compare). They take a built problem (problem.Problem), never a configuration file.
Imports the layers below."""
