"""YAML as people write it: PyYAML's safe loader with YAML 1.2's numbers.

PyYAML follows YAML 1.1, where a float needs a dot, so `jitter: 2e-1` and `[-1e9, 1e9]` read as
strings and a setting written as a number was refused as "not a number". The float resolver
below is YAML 1.2's core schema's (the dot optional, `-.5` a number), added after PyYAML's own,
so what PyYAML reads as an int or a float it still reads the same way.
"""
from __future__ import annotations

import re

import yaml


class SafeLoader(yaml.SafeLoader):
    pass


SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def load(text: str):
    """One YAML document as Python data (yaml.YAMLError, or RecursionError when nested deeper than
    Python's stack, for a bad one)."""
    return yaml.load(text, SafeLoader)
