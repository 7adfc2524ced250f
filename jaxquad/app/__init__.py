"""Layer 6, the application: scenario configuration and presets (scenario, keys), running and reporting a scenario
(report, tuning_report), the saturation comparison and the thesis reproduction built from presets (compare,
reproduce), plotting and the command line (cli)."""
