"""A counter of XLA backend compiles (jax.monitoring), shared by the tests that watch compile counts."""

from jax import monitoring


class CompileCounter:
    def __init__(self):
        self.count = 0
        monitoring.register_event_duration_secs_listener(self)

    def __call__(self, event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            self.count += 1


COMPILES = CompileCounter()
