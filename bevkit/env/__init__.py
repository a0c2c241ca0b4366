"""Driving environments: the privileged ROACH environment (`bevkit/Roach-v0`) and its
observation pipelines (SPEC 7, 12). Importing this package registers the environment id."""

from bevkit.env.roach_env import ENV_ID, RoachEnv, register  # noqa: F401

register()
