"""A safe YAML loader that also reads the files rl-baselines3-zoo writes (OrderedDict and tuple tags)."""

from __future__ import annotations

from typing import Any

import yaml


class ZooSafeLoader(yaml.SafeLoader):
    """
    ``yaml.SafeLoader`` plus the two python tags the zoo's ``config.yml`` / ``args.yml`` use.

    Only ``tuple`` and ``collections.OrderedDict`` are constructed; any other python tag (for example
    ``!!python/object/apply:os.system``) is refused as by ``SafeLoader``.
    """


def _tuple(loader: yaml.SafeLoader, node: yaml.Node) -> tuple:
    return tuple(loader.construct_sequence(node, deep=True))  # type: ignore[arg-type]


def _ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> dict:
    # The zoo writes OrderedDict([...]) as a sequence holding one list of [key, value] pairs.
    (pairs,) = node.value  # type: ignore[misc]
    return {key: value for key, value in loader.construct_sequence(pairs, deep=True)}


ZooSafeLoader.add_constructor("tag:yaml.org,2002:python/tuple", _tuple)
ZooSafeLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _ordered_dict)


def load_zoo_yaml(stream: Any) -> Any:
    """Parse YAML written by the zoo (or any plain YAML) without executing anything."""
    return yaml.load(stream, Loader=ZooSafeLoader)  # a SafeLoader subclass
