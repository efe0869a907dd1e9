"""Exception types of sb3_pnf. Each message says what was wrong and what to do about it."""


class DatasetError(ValueError):
    """An offline dataset is missing, unreadable, or does not match the environment."""


class ConfigurationError(ValueError):
    """A hyperparameter or argument is out of range or unknown."""


class DivergenceError(RuntimeError):
    """Training produced NaN or inf in a loss, a Q-value or a model rollout."""



class CheckpointError(ValueError):
    """A model or checkpoint file is missing a part, truncated, corrupt, or was written by another algorithm."""
