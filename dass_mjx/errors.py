"""The one error a bad configuration raises (env, PPO, supervised, population, presets), before
anything compiles; the message names the field and what it expected. env.ConfigError,
ppo.ConfigError and supervised.ConfigError are this class."""


class ConfigError(ValueError):
    """A configuration value is invalid or inconsistent; the message names it."""
