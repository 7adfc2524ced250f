"""Layer 2, the control laws: the contract every controller fulfils and the ControlArgs it is given (base), the
saturation (4.13)-(4.15) (saturation), integral action (integral), the state-feedback law of Section 4
(state_feedback), the output-feedback law of Section 5 (output_feedback), and a formation: a member's neighbour terms
(coupling) and N coupled state-feedback drones (formation). Imports jaxquad.core and jaxquad.model."""
