"""The study's error: a study file or study folder that cannot be used, worded with the file and the key."""

from __future__ import annotations

from pathlib import Path

from sb3_pnf.common.errors import ConfigurationError


class StudyError(ConfigurationError):
    """A study file or study folder that cannot be used; the message names the file and the key."""


def where_in_file(path: Path, key: str) -> str:
    """
    How a message names a place in a study file: ``PATH: key `KEY```.

    :param path: the study file
    :param key: the dotted key (``tuning.maze.seeds``)
    """
    return f"{path}: key `{key}`"
