"""bevkit: what does a reinforcement-learning driver need to see?

A light urban simulator on highway-env, a dataset of perturbed autopilot driving, perception
models that predict the privileged bird's-eye view from cameras, and the closed-loop study of
what each swap costs.
"""

__version__ = "0.1.0"


class BevkitError(Exception):
    """An error caused by the user's input: the message says what was wrong and how to fix it."""


# numba's cache does not see edits to kernels compiled in from other modules (kernel_cache.py)
from bevkit import kernel_cache as _kernel_cache  # noqa: E402

_kernel_cache.refresh()
