"""jaxquad: a differentiable JAX simulator of the Parrot Mambo under the Lefeber et al. tracking controllers."""

import jax

jax.config.update("jax_enable_x64", True)
