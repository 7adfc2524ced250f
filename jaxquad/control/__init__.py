"""Layer 2, the control laws: the contract every controller fulfils (base), the saturation (4.13)-(4.15), the
state-feedback law of Section 4 and the output-feedback law of Section 5. Imports jaxquad.core and jaxquad.model."""
