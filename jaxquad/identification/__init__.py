"""Identification: flight logs (log), logs written by simulation (recording), the fitted parameters (parameters),
the multiple-shooting fit (fit) and what its Fisher information says (fisher); docs/identification.md."""
